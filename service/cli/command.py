"""How every `viewfinder` command is declared and shown: `CommandApp` and `Command`.

- Help is plain text, never markup: a bracketed word in a help string
  (`pip install 'viewfinder[cluster]'`) prints as written, where typer's rich markup mode
  takes it for a style tag and drops it. Each paragraph (text between blank lines) is
  wrapped to the terminal's width, so the line breaks inside a docstring's paragraph are
  not kept.
- The usage line names arguments as the docstrings do, in capitals: `IMAGES_DIR`,
  `FILES...` (one or more), `[IMAGES]...` (any number); flags show no value type.
- A value a validator refuses (a mode that is not one of the choices) is reported as
  click reports every bad value: `Invalid value for '--verify': 'magic' is not one of
  'none', 'ransac', 'hough'.`, without the validation library's wording around it.
- Shell completion is installed by the top-level `viewfinder` only, not by each command.
"""

from __future__ import annotations

import inspect
from typing import Any

import typer
from typer.core import TyperCommand


def argument_name(param: Any) -> str:
    """How help names an argument: its metavar, else its name in capitals, with `...`
    when it takes several values (`IMAGES_DIR`, `FILES...`)."""
    name = param.metavar or param.name.upper()
    return f"{name}..." if param.nargs != 1 else name


def argument_usage(param: Any) -> str:
    """The argument in the usage line: `argument_name`, in brackets when it may be left
    out (`[IMAGES]...`)."""
    if param.required:
        return argument_name(param)
    name = param.metavar or param.name.upper()
    return f"[{name}]..." if param.nargs != 1 else f"[{name}]"


#: pydantic's error types of a number outside an option's `min`/`max`.
_RANGE_ERRORS = frozenset({"greater_than_equal", "greater_than", "less_than_equal", "less_than"})
#: pydantic's error types of a value that is not a number, and the type click names.
_NUMBER_ERRORS = {"int_parsing": "integer", "int_from_float": "integer", "float_parsing": "float"}


def number_range(param: Any) -> str:
    """`x>=1`, `x<=9` or `0<=x<=128`: the range of an option's `min` and `max`, as help
    shows it."""
    if param.min is None:
        return f"x<={param.max}"
    return f"x>={param.min}" if param.max is None else f"{param.min}<=x<={param.max}"


def refused_value_message(exc: typer.BadParameter) -> str:
    """The message of a refused value in click's words: a validator's own when it raised a
    `ValueError` (`'magic' is not one of 'none', 'ransac', 'hough'.`), `0 is not in the
    range x>=1.`, `'abc' is not a valid integer.`; typer's otherwise. (typer validates
    values with pydantic, whose errors read `Value error, …`, `Input should be …`.)"""
    errors = getattr(exc.__cause__, "errors", None)
    first = (errors() or [{}])[0] if callable(errors) else {}
    kind, value = first.get("type"), first.get("input")
    if kind == "value_error" and "error" in first.get("ctx", {}):
        return str(first["ctx"]["error"])
    if kind in _RANGE_ERRORS and exc.param is not None:
        return f"{value} is not in the range {number_range(exc.param)}."
    if kind in _NUMBER_ERRORS:
        return f"{value!r} is not a valid {_NUMBER_ERRORS[kind]}."
    return exc.message


#: Keep a bracketed note (`[default: 200]`) on one line while help wraps: its spaces and
#: hyphens, made unbreakable for the wrapping, and back after it.
_UNBREAKABLE = {" ": "\N{NO-BREAK SPACE}", "-": "\N{NON-BREAKING HYPHEN}"}


def unbroken_note(help_text: str) -> str:
    """`help_text` with the note click appends (`  [default: 200]`) made unbreakable, so
    that wrapping never splits it."""
    text, separator, note = help_text.rpartition("  [")
    if not separator or not note.endswith("]"):
        return help_text
    return text + separator + note.translate(str.maketrans(_UNBREAKABLE))


def breakable(text: str) -> str:
    """`text` with the characters `unbroken_note` replaced given back."""
    return text.translate(str.maketrans({v: k for k, v in _UNBREAKABLE.items()}))


def first_paragraph(help_text: str) -> str:
    """The first paragraph of a docstring, on one line: what a group lists."""
    return " ".join(inspect.cleandoc(help_text).split("\n\n")[0].split())


class Command(TyperCommand):
    """A command whose help and usage read as the module docstring says."""

    def __init__(self, **kwargs: Any) -> None:
        # Listed whole by its group (click would cut a short help to fit one line).
        if not kwargs.get("short_help") and kwargs.get("help"):
            kwargs["short_help"] = first_paragraph(kwargs["help"])
        super().__init__(**kwargs)

    def collect_usage_pieces(self, ctx: Any) -> list[str]:
        pieces = [self.options_metavar] if self.options_metavar else []
        pieces += [
            argument_usage(param)
            for param in self.get_params(ctx)
            if param.param_type_name == "argument"
        ]
        return pieces

    def format_options(self, ctx: Any, formatter: Any) -> None:
        arguments, options = [], []
        for param in self.get_params(ctx):
            record = param.get_help_record(ctx)
            if record is None:
                continue
            name, help_text = record
            if param.param_type_name == "argument":
                name = argument_name(param)
            (arguments if param.param_type_name == "argument" else options).append(
                (name, unbroken_note(help_text))
            )
        for title, rows in (("Arguments", arguments), ("Options", options)):
            if rows:
                with formatter.section(title):
                    start = len(formatter.buffer)
                    formatter.write_dl(rows)
                    formatter.buffer[start:] = map(breakable, formatter.buffer[start:])

    def parse_args(self, ctx: Any, args: list[str]) -> list[str]:
        try:
            return super().parse_args(ctx, args)
        except typer.BadParameter as exc:
            exc.message = refused_value_message(exc)
            raise


class CommandApp(typer.Typer):
    """A `typer.Typer` of `Command`s with plain-text help and no completion options."""

    def __init__(self, **kwargs: Any) -> None:
        kwargs.setdefault("add_completion", False)
        kwargs.setdefault("rich_markup_mode", None)
        super().__init__(**kwargs)

    def command(self, name: str | None = None, *, cls: Any = None, **kwargs: Any) -> Any:
        return super().command(name, cls=cls or Command, **kwargs)
