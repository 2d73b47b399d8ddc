"""Small JPEG previews of indexed images, so the service never keeps the originals."""

from __future__ import annotations

import io

from PIL import Image, ImageOps

#: Longer side (px) of a thumbnail: the web page shows hits at 96 × 72 CSS px, sharp on a
#: 1.67× screen at this size.
THUMBNAIL_SIDE = 160
#: JPEG quality of a thumbnail: a Huffman-optimised quality-75 JPEG of this side keeps a
#: preview at a few kilobytes, small enough to store with every image and send with every hit.
THUMBNAIL_QUALITY = 75


def make_thumbnail(
    data: bytes, max_side: int = THUMBNAIL_SIDE, quality: int = THUMBNAIL_QUALITY
) -> bytes | None:
    """A JPEG of at most `max_side` px on its longer side, EXIF orientation applied;
    None when the bytes cannot be decoded (decoding errors are reported by `decode_image`)."""
    try:
        image = Image.open(io.BytesIO(data))
        image.draft("RGB", (max_side * 2, max_side * 2))
        image = ImageOps.exif_transpose(image)
        if image.mode not in ("RGB", "L"):
            if image.mode in ("I;16", "I;16B", "I;16L", "I", "F"):
                image = image.point(lambda v: v / 256).convert("L")
            else:
                image = image.convert("RGBA")
                background = Image.new("RGB", image.size, (255, 255, 255))
                background.paste(image, mask=image.getchannel("A"))
                image = background
        image.thumbnail((max_side, max_side))
        out = io.BytesIO()
        image.save(out, "JPEG", quality=quality, optimize=True)
        return out.getvalue()
    except Exception:  # noqa: BLE001 — a preview is optional; the index entry is not
        return None
