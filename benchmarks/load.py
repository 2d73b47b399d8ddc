#!/usr/bin/env python
"""Mixed load on one or more Viewfinder replicas, then a consistency check through the API.

    python benchmarks/load.py --url http://127.0.0.1:8001 --url http://127.0.0.1:8002 \\
        --clients 16 --seconds 60 --write-ratio 0.2

`--clients` threads send requests for `--seconds`, each to a replica chosen at random: with
probability `--write-ratio` a write (an add under a fresh id, or a delete of an image this
run added and saw acknowledged; `--delete-share` of the writes are deletes while there is
one to delete), otherwise a search with a photo. After every acknowledged write the same
client fetches the id from another replica (`GET /v1/images/{id}`): an add must be there, a
delete must be gone (`stale_reads` counts the replies that disagree).

Every acknowledged add and delete is recorded with the moment its response arrived. When
the clients have stopped, every replica is checked:

- `lost_acknowledged_adds`: (replica, id) pairs of acknowledged adds never deleted that the
  replica does not return by id, or does not list in `GET /v1/images`;
- `deleted_returned`: hits of a deleted id in a search sent after its delete was
  acknowledged (during the run, or the final searches of every photo on every replica),
  plus (replica, id) pairs a replica still returns by id or lists.

Against a sharded index, a search answered without some shard (`"partial": true`) counts
in `partial_searches`, and a write refused because its shard did not answer (503
`shard_unavailable`, nothing written) in `refused_writes`, not in `errors`.

Photos: `--images DIR` (every image in it is both added and searched with), or by default the
demo collection made from scikit-image's photos (`viewfinder.service.evaluation.demo_collection`):
its images are added and its warped copies searched with. The images the run added are
deleted again at the end (`--keep` leaves them). Progress goes to stderr; the last line on
stdout is one JSON object with the figures. Exit status 1 when any check failed.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import tempfile
import threading
import time
import uuid
from collections import Counter, defaultdict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import quote

import httpx
import numpy as np

#: Status of a successful reply, per kind of request.
EXPECTED = {"search": 200, "add": 201, "delete": 204}


@dataclass(frozen=True)
class Photos:
    """What the clients send: `add` photos under fresh ids, `search` photos as queries."""

    add: list[tuple[str, bytes]]
    search: list[tuple[str, bytes]]


def load_photos(images: Path | None, workdir: Path) -> Photos:
    """The photos of `images` (all of them both added and searched with), or the demo
    collection written under `workdir`."""
    from viewfinder.indexer.image_files import find_images

    if images is not None:
        photos = [(image_id, path.read_bytes()) for image_id, path in find_images(images)]
        if not photos:
            raise SystemExit(f"no images in {images}")
        return Photos(photos, photos)
    from viewfinder.service.evaluation.demo_collection import make_demo_collection

    collection = make_demo_collection(workdir)
    return Photos(
        [(image_id, path.read_bytes()) for image_id, path in find_images(collection.images_dir)],
        [(q.image_id, q.path.read_bytes()) for q in collection.queries],
    )


def image_path(image_id: str) -> str:
    return f"/v1/images/{quote(image_id, safe='/')}"


@dataclass
class Ledger:
    """Everything the run did and saw, shared by the client threads."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    added: dict[str, float] = field(
        default_factory=dict
    )  # id → monotonic time its add was acknowledged
    deleted: dict[str, float] = field(default_factory=dict)  # id → when its delete was acknowledged
    deletable: list[str] = field(
        default_factory=list
    )  # acknowledged, not deleted, no delete in flight
    uncertain: set[str] = field(
        default_factory=set
    )  # a delete failed: the outcome is unknown, not checked
    latencies: dict[str, list[float]] = field(
        default_factory=lambda: defaultdict(list)
    )  # kind → ms
    errors: Counter = field(default_factory=Counter)  # kind → failed requests
    error_samples: list[str] = field(default_factory=list)
    stale_reads: int = 0
    searches: list[tuple[float, list[str]]] = field(default_factory=list)  # (sent at, hit ids)
    partial_searches: int = 0  # answered without some shard of a sharded index
    refused_writes: Counter = field(default_factory=Counter)  # kind → 503 shard_unavailable

    def record(self, kind: str, ms: float, ok: bool, detail: str = "") -> None:
        with self.lock:
            self.latencies[kind].append(ms)
            if not ok:
                self.errors[kind] += 1
                if len(self.error_samples) < 10:
                    self.error_samples.append(f"{kind}: {detail}"[:300])

    def take_deletable(self, rng: random.Random) -> str | None:
        with self.lock:
            if not self.deletable:
                return None
            i = rng.randrange(len(self.deletable))
            self.deletable[i], self.deletable[-1] = self.deletable[-1], self.deletable[i]
            return self.deletable.pop()


def refused(response: httpx.Response) -> bool:
    """Whether `response` is a write a sharded index refused, having written nothing, for
    its shard did not answer (503 `shard_unavailable`)."""
    if response.status_code != 503:
        return False
    try:
        return response.json()["error"]["code"] == "shard_unavailable"
    except (ValueError, KeyError, TypeError):
        return False


def timed(ledger: Ledger, kind: str, send, expected: tuple[int, ...]) -> httpx.Response | None:  # noqa: ANN001
    """Send one request (`send()`), record its latency and whether its status was expected
    (a write refused by a sharded index whose shard is down is counted apart, not as an
    error, and returned: the caller knows nothing was written)."""
    start = time.perf_counter()
    try:
        response = send()
    except httpx.HTTPError as exc:
        ledger.record(kind, (time.perf_counter() - start) * 1e3, False, repr(exc))
        return None
    if kind in ("add", "delete") and refused(response):
        with ledger.lock:
            ledger.latencies[kind].append((time.perf_counter() - start) * 1e3)
            ledger.refused_writes[kind] += 1
        return response
    ok = response.status_code in expected
    ledger.record(
        kind,
        (time.perf_counter() - start) * 1e3,
        ok,
        f"{response.status_code} {response.text[:200]}",
    )
    return response if ok else None


class Client:
    """One simulated user: a connection to each replica and its own random stream."""

    def __init__(
        self,
        number: int,
        urls: list[str],
        photos: Photos,
        ledger: Ledger,
        args: argparse.Namespace,
        run: str,
    ) -> None:
        self.rng = random.Random(args.seed * 1000 + number)
        headers = {"Authorization": f"Bearer {args.api_key}"} if args.api_key else {}
        self.replicas = [
            httpx.Client(base_url=url, timeout=args.timeout, headers=headers) for url in urls
        ]
        self.photos, self.ledger, self.args = photos, ledger, args
        self.prefix = f"load/{run}/{number}-"
        self.num_added = 0

    def close(self) -> None:
        for replica in self.replicas:
            replica.close()

    def other(self, replica: int) -> httpx.Client:
        """A replica other than `replica` (the same one when there is only one)."""
        choices = [i for i in range(len(self.replicas)) if i != replica] or [replica]
        return self.replicas[self.rng.choice(choices)]

    def run(self, deadline: float) -> None:
        while time.monotonic() < deadline:
            replica = self.rng.randrange(len(self.replicas))
            if self.rng.random() < self.args.write_ratio:
                target = (
                    self.ledger.take_deletable(self.rng)
                    if self.rng.random() < self.args.delete_share
                    else None
                )
                if target is not None:
                    self.delete(replica, target)
                else:
                    self.add(replica)
            else:
                self.search(replica)

    def search(self, replica: int) -> None:
        name, data = self.rng.choice(self.photos.search)
        sent = time.monotonic()
        response = timed(
            self.ledger,
            "search",
            lambda: self.replicas[replica].post(
                "/v1/search",
                params={"top_k": self.args.top_k, "verify": self.args.verify},
                files={"file": (name, data)},
            ),
            (200,),
        )
        if response is not None:
            body = response.json()
            hits = [hit["image_id"] for hit in body["results"]]
            with self.ledger.lock:
                self.ledger.searches.append((sent, hits))
                self.ledger.partial_searches += bool(body.get("partial"))

    def add(self, replica: int) -> None:
        name, data = self.rng.choice(self.photos.add)
        image_id = f"{self.prefix}{self.num_added}"
        self.num_added += 1
        response = timed(
            self.ledger,
            "add",
            lambda: self.replicas[replica].post(
                "/v1/images",
                files={"file": (name, data)},
                data={"image_id": image_id, "metadata": json.dumps({"photo": name})},
            ),
            (201,),
        )
        if response is None or refused(response):
            return  # not acknowledged: its outcome is unknown (or nothing), and it is not checked
        with self.ledger.lock:
            self.ledger.added[image_id] = time.monotonic()
        self.read_back(replica, image_id, stale_status=404)
        with self.ledger.lock:
            self.ledger.deletable.append(image_id)

    def delete(self, replica: int, image_id: str) -> None:
        response = timed(
            self.ledger,
            "delete",
            lambda: self.replicas[replica].delete(image_path(image_id)),
            (204,),
        )
        if response is None:
            with self.ledger.lock:  # unknown outcome: neither checked nor deleted again
                self.ledger.uncertain.add(image_id)
            return
        if refused(response):  # nothing was written: the image is still there
            with self.ledger.lock:
                self.ledger.deletable.append(image_id)
            return
        with self.ledger.lock:
            self.ledger.deleted[image_id] = time.monotonic()
        self.read_back(replica, image_id, stale_status=200)

    def read_back(self, replica: int, image_id: str, stale_status: int) -> None:
        """Get `image_id` from another replica than the one just written to, and count a
        stale read when it answers `stale_status` (404 after an add, 200 after a delete)."""
        fetched = timed(
            self.ledger, "get", lambda: self.other(replica).get(image_path(image_id)), (200, 404)
        )
        if fetched is not None and fetched.status_code == stale_status:
            with self.ledger.lock:
                self.ledger.stale_reads += 1


def listed_ids(client: httpx.Client, prefix: str, page_size: int = 500) -> set[str] | None:
    """Every id of `GET /v1/images` starting with `prefix`, page by page; None on an error."""
    found: set[str] = set()
    offset = 0
    while True:
        response = client.get("/v1/images", params={"offset": offset, "limit": page_size})
        if response.status_code != 200:
            return None
        page = response.json()
        found |= {
            image["image_id"] for image in page["images"] if image["image_id"].startswith(prefix)
        }
        offset += len(page["images"])
        if not page["images"] or offset >= page["total"]:
            return found


def check(
    urls: list[str], photos: Photos, ledger: Ledger, args: argparse.Namespace, run: str
) -> dict:
    """The consistency figures, read back from every replica after the run."""
    headers = {"Authorization": f"Bearer {args.api_key}"} if args.api_key else {}
    replicas = [httpx.Client(base_url=url, timeout=args.timeout, headers=headers) for url in urls]
    surviving = sorted(set(ledger.added) - set(ledger.deleted) - ledger.uncertain)
    deleted = sorted(ledger.deleted)
    failures = Counter()

    def status(job: tuple[httpx.Client, str]) -> int | None:
        client, image_id = job
        try:
            return client.get(image_path(image_id)).status_code
        except httpx.HTTPError:
            return None

    def search(job: tuple[httpx.Client, tuple[str, bytes]]) -> list[str] | None:
        client, photo = job
        try:
            response = client.post(
                "/v1/search",
                params={"top_k": args.top_k, "verify": args.verify},
                files={"file": photo},
            )
        except httpx.HTTPError:
            return None
        return (
            [hit["image_id"] for hit in response.json()["results"]]
            if response.status_code == 200
            else None
        )

    with ThreadPoolExecutor(args.clients) as pool:
        survivors = list(pool.map(status, [(c, i) for c in replicas for i in surviving]))
        gone = list(pool.map(status, [(c, i) for c in replicas for i in deleted]))
        sent = time.monotonic()
        final = list(
            pool.map(
                search,
                [(c, photo) for c in replicas for photo in photos.search[: args.final_searches]],
            )
        )
    lost = sum(s == 404 for s in survivors)  # any other failure is a check error, below
    returned = sum(s == 200 for s in gone)
    failures["get"] += sum(s not in (200, 404) for s in survivors + gone)
    failures["search"] += sum(hits is None for hits in final)
    # A hit on a deleted id in a search sent after the delete was acknowledged.
    searches = ledger.searches + [(sent, hits) for hits in final if hits is not None]
    returned_in_search = sum(
        1 for at, hits in searches for i in hits if i in ledger.deleted and at > ledger.deleted[i]
    )
    # How often the run's own images were hits at all: the check above has teeth only if so.
    own_hits = sum(1 for _, hits in searches for i in hits if i.startswith(f"load/{run}/"))
    listed_missing = listed_deleted = 0
    for client in replicas:
        listed = listed_ids(client, f"load/{run}/")
        if listed is None:
            failures["list"] += 1
            continue
        listed_missing += len(set(surviving) - listed)
        listed_deleted += len(listed & set(deleted))
    if not args.keep:
        for image_id in surviving:
            replicas[0].delete(image_path(image_id))
    for client in replicas:
        client.close()
    return {
        "lost_acknowledged_adds": lost + listed_missing,
        "deleted_returned": returned_in_search + returned + listed_deleted,
        "deleted_in_search_results": returned_in_search,
        "added_in_search_results": own_hits,
        "check_errors": sum(failures.values()),
        "checked_ids": {"surviving": len(surviving), "deleted": len(deleted)},
        "final_searches": len(final),
    }


def percentiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50_ms": None, "p95_ms": None}
    p50, p95 = np.percentile(values, [50, 95])
    return {"p50_ms": round(float(p50), 1), "p95_ms": round(float(p95), 1)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--url", action="append", required=True, help="a replica's base URL (repeat for each)"
    )
    parser.add_argument("--clients", type=int, default=16, help="concurrent clients (threads)")
    parser.add_argument(
        "--seconds", type=float, default=60.0, help="how long the clients send requests"
    )
    parser.add_argument(
        "--write-ratio", type=float, default=0.2, help="share of requests that are writes"
    )
    parser.add_argument(
        "--delete-share",
        type=float,
        default=0.5,
        help="share of the writes that delete an image this run added (when there is one)",
    )
    parser.add_argument(
        "--images", type=Path, default=None, help="folder of photos (default: the demo collection)"
    )
    parser.add_argument("--top-k", type=int, default=50, help="hits asked for per search")
    parser.add_argument("--verify", default="ransac", choices=("none", "ransac", "hough"))
    parser.add_argument(
        "--final-searches", type=int, default=8, help="photos searched on every replica at the end"
    )
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds a request may take")
    parser.add_argument("--seed", type=int, default=0, help="seeds each client's choices")
    parser.add_argument(
        "--api-key", default=None, help="sent as a Bearer token (writes need one when keys are set)"
    )
    parser.add_argument(
        "--keep", action="store_true", help="leave the images the run added in the index"
    )
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="viewfinder-load-") as workdir:
        photos = load_photos(args.images, Path(workdir))
    run = uuid.uuid4().hex[:8]
    ledger = Ledger()
    clients = [Client(n, args.url, photos, ledger, args, run) for n in range(args.clients)]
    print(
        f"{args.clients} clients on {len(args.url)} replicas for {args.seconds:g} s "
        f"({len(photos.add)} photos to add, {len(photos.search)} to search with)",
        file=sys.stderr,
    )
    started = time.monotonic()
    threads = [threading.Thread(target=c.run, args=(started + args.seconds,)) for c in clients]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    elapsed = time.monotonic() - started
    for client in clients:
        client.close()
    print(f"run over after {elapsed:.1f} s; checking every replica", file=sys.stderr)
    consistency = check(args.url, photos, ledger, args, run)

    every = [ms for values in ledger.latencies.values() for ms in values]
    summary = {
        "requests": len(every),
        "errors": sum(ledger.errors.values()),
        "lost_acknowledged_adds": consistency.pop("lost_acknowledged_adds"),
        "deleted_returned": consistency.pop("deleted_returned"),
        "stale_reads": ledger.stale_reads,
        "partial_searches": ledger.partial_searches,
        "refused_writes": dict(ledger.refused_writes),
        "throughput_rps": round(len(every) / elapsed, 2),
        **percentiles(every),
        "per_kind": {
            kind: {"requests": len(values), "errors": ledger.errors[kind], **percentiles(values)}
            for kind, values in sorted(ledger.latencies.items())
        },
        "acknowledged": {"adds": len(ledger.added), "deletes": len(ledger.deleted)},
        **consistency,
        "replicas": len(args.url),
        "clients": args.clients,
        "seconds": round(elapsed, 1),
        "write_ratio": args.write_ratio,
        "verify": args.verify,
        "top_k": args.top_k,
    }
    for sample in ledger.error_samples:
        print(f"error: {sample}", file=sys.stderr)
    print(json.dumps(summary))
    failed = (
        summary["errors"]
        or summary["lost_acknowledged_adds"]
        or summary["deleted_returned"]
        or summary["stale_reads"]
        or summary["check_errors"]
    )
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
