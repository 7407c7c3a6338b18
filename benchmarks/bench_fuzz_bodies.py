"""Random request bodies against every POST route of a real ``progvalve serve``, through one
kept-alive connection: counts responses by status, responses >= 500 and dropped connections.

The bodies mix the run config's own field names (nested as in a config, a batch base, a
sweep, a tuning scenario) with arbitrary values: integers far beyond 64 bits, negative ones,
the 2**63 edges, 1e308, tiny and non-integral floats, strings, lists, objects and nulls.
Uploads get random CSV-like files. Path ids are real ones (a stored run, batch, tuning, ...)
or random strings. A dropped connection is one the server closed (a ``Connection: close``
answer, a reset, or no answer): the client reconnects and counts it.

    python benchmarks/bench_fuzz_bodies.py [--bodies 2000] [--seed 1]
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import http.client
import json
import random
import re
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import quote

import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from progvalve import RunConfig  # noqa: E402
from tests.server.serverproc import running_server, server_env  # noqa: E402


def _leaf_paths(value: Any, prefix: str = "") -> list[str]:
    if isinstance(value, dict):
        return [p for k, v in value.items() for p in _leaf_paths(v, f"{prefix}{k}.")]
    if isinstance(value, list):
        return [p for i, v in enumerate(value) for p in _leaf_paths(v, f"{prefix[:-1]}[{i}].")]
    return [prefix[:-1]]


CONFIG = RunConfig().to_dict()
PATHS = _leaf_paths(CONFIG)
TOP = list(CONFIG)


class Bodies:
    """Random JSON values and bodies (seeded)."""

    def __init__(self, seed: int) -> None:
        self.rng = random.Random(seed)

    def number(self) -> Any:
        r = self.rng
        return r.choice(
            [
                lambda: r.randint(-(2**100), 2**100),
                lambda: r.choice([2**63, 2**63 - 1, -(2**63), -(2**63) - 1, 2**64, -1, 0]),
                lambda: r.randint(-1000, 1000),
                lambda: r.choice([1e308, -1e308, 5e-324, 1e-300, 1.0000000000000002, 0.5]),
                lambda: r.uniform(-1e6, 1e6),
                lambda: 10 ** r.randint(0, 400) * r.choice([1, -1]),
            ]
        )()

    def value(self, depth: int = 0) -> Any:
        r = self.rng
        kind = r.random()
        if kind < 0.55 or depth > 2:
            return self.number()
        if kind < 0.65:
            return r.choice(["", "arc", "x" * r.randint(0, 50), "=1+2", "\u202e", "NaN"])
        if kind < 0.72:
            return r.choice([None, True, False])
        if kind < 0.86:
            return [self.value(depth + 1) for _ in range(r.randint(0, 6))]
        return {r.choice([*TOP, "x"]): self.value(depth + 1) for _ in range(r.randint(0, 3))}

    def config(self) -> dict[str, Any]:
        """A partial run config with a few fields set to random values."""
        cfg: dict[str, Any] = {"duration_s": self.rng.choice([0.01, 0.05, self.number()])}
        for path in self.rng.sample(PATHS, self.rng.randint(0, 4)):
            node = cfg
            parts = re.findall(r"[^.\[\]]+|\[\d+\]", path)
            for part in parts[:-1]:
                key = part.strip("[]")
                if part.startswith("["):  # a list: set the whole list instead
                    break
                node = node.setdefault(key, {}) if isinstance(node.get(key, {}), dict) else node
            node[parts[-1].strip("[]")] = self.value()
        return cfg

    def body(self, route: str) -> Any:
        r = self.rng
        if r.random() < 0.1:
            return self.value()
        if route == "/api/runs":
            return self.config()
        if route == "/api/batches":
            sweep = {r.choice(PATHS): [self.value() for _ in range(r.randint(0, 3))]}
            return {"base": self.config(), "sweep": sweep}
        if route == "/api/tunings":
            return {
                "scenario": self.config(),
                "weights": {k: self.number() for k in ("tracking", "energy", "chatter")},
                "max_evals": self.number(),
                "max_factor": self.number(),
            }
        if route == "/api/calibrations":
            return {"run_ids": [self.value() for _ in range(r.randint(0, 3))], "x": self.value()}
        return {k: self.value() for k in r.sample(TOP, r.randint(0, 3))}

    def csv(self) -> bytes:
        rows = ["command_pct,dp_bar,q_lpm"]
        for _ in range(self.rng.randint(0, 20)):
            rows.append(",".join(str(self.number()) for _ in range(3)))
        return ("\n".join(rows) + "\n").encode()


def post_routes(url: str) -> list[str]:
    doc = httpx.get(f"{url}/openapi.json").json()
    return sorted(p for p, item in doc["paths"].items() if "post" in item)


def multipart(fields: dict[str, bytes | str], boundary: str = "fuzzb0undary") -> bytes:
    out = []
    for name, value in fields.items():
        data = value if isinstance(value, bytes) else value.encode()
        extra = '; filename="f.csv"' if isinstance(value, bytes) else ""
        out.append(
            f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"{extra}\r\n\r\n'.encode()
            + data
            + b"\r\n"
        )
    return b"".join(out) + f"--{boundary}--\r\n".encode()


def measure(url: str, n_bodies: int, seed: int = 1) -> dict[str, Any]:
    """Send ``n_bodies`` random POSTs over one kept-alive connection."""
    gen = Bodies(seed)
    host, port = url.removeprefix("http://").split(":")
    with httpx.Client(base_url=url, timeout=30) as api:
        run = api.post("/api/runs", json={"duration_s": 0.01}).json()["id"]
        batch = api.post("/api/batches", json={"sweep": {"duration_s": [0.01]}}).json()["id"]
    ids = {"run_id": run, "batch_id": batch}
    routes = post_routes(url)
    statuses: collections.Counter[int] = collections.Counter()
    server_errors: list[str] = []
    dropped = 0
    conn = http.client.HTTPConnection(host, int(port), timeout=60)
    t0 = time.perf_counter()
    for i in range(n_bodies):
        template = routes[i % len(routes)]
        path = re.sub(
            r"\{(\w+)\}",
            lambda m: (
                ids.get(m[1], "x")
                if gen.rng.random() < 0.5
                else quote(str(gen.value())[:40], safe="")
            ),
            template,
        )
        if template == "/api/flowmaps":
            fields: dict[str, bytes | str] = {"file": gen.csv()}
            if gen.rng.random() < 0.5:
                fields["max_current_ma"] = str(gen.number())
            if gen.rng.random() < 0.3:
                fields["name"] = str(gen.value())
            data = multipart(fields)
            headers = {"Content-Type": "multipart/form-data; boundary=fuzzb0undary"}
        else:
            data = json.dumps(gen.body(template)).encode()
            headers = {"Content-Type": "application/json"}
        try:
            conn.request("POST", path, body=data, headers=headers)
            r = conn.getresponse()
            text = r.read()
        except (http.client.HTTPException, OSError) as exc:
            dropped += 1
            server_errors.append(f"{template}: {type(exc).__name__}: {exc}")
            conn.close()
            conn = http.client.HTTPConnection(host, int(port), timeout=60)
            continue
        statuses[r.status] += 1
        if r.status >= 500:
            server_errors.append(f"{template} {r.status}: {text[:200]!r} <- {data[:200]!r}")
        if (r.getheader("connection") or "").lower() == "close":
            dropped += 1
            conn.close()
            conn = http.client.HTTPConnection(host, int(port), timeout=60)
    wall = time.perf_counter() - t0
    conn.close()
    with httpx.Client(base_url=url, timeout=30) as api:  # stop what the bodies queued
        for rec in api.get("/api/runs", params={"status": "queued", "limit": 1000}).json():
            api.post(f"/api/runs/{rec['id']}/cancel")
    return {
        "bodies": n_bodies,
        "routes": routes,
        "statuses": dict(sorted(statuses.items())),
        "responses_5xx": sum(v for k, v in statuses.items() if k >= 500),
        "dropped_connections": dropped,
        "examples": server_errors[:5],
        "wall_s": round(wall, 2),
    }


@contextlib.contextmanager
def serve(data_dir: Path) -> Iterator[str]:
    log = data_dir.parent / "server.log"
    with running_server(data_dir, log, env=server_env(PROGVALVE_WORKERS="1")) as server:
        yield server.url


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bodies", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp, serve(Path(tmp) / "store") as url:
        out = measure(url, args.bodies, args.seed)
    print(json.dumps(out, indent=2))
    return 0 if out["responses_5xx"] == 0 and out["dropped_connections"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
