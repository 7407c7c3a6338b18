"""A batch of runs through the REST API of a running service, with ``progvalve.client``.

A batch is a base run config and a sweep: a list of values for each of some run-config paths
(``payload_kg``, ``controller``, ``valves[2].gain_error``, ...). The service expands it into
every combination, validates all of them before storing anything, queues them fairly beside
other work and fills a metrics table as runs finish (docs/service/api.md, §Batches). Here:
ARC and DRC, each at 0 and 25 kg, with the valve errors of the paper's experiment — the
paper's Fig. 3 as four queued jobs — and the ratio DRC/ARC of the final error at each payload.
The base config asks for the ideal model (``"profile": "ideal"``, the paper's); the service's
default is the rig profile (docs/model/rig.md).

Start a service first (``bash scripts/serve.sh``), then

Run:  python examples/rest_batch.py [--url http://127.0.0.1:8000]
The URL defaults to the environment variable PROGVALVE_URL, else http://127.0.0.1:8000.
Prints the batch's metrics table.
"""

from __future__ import annotations

import argparse
import os
from typing import Any

from progvalve.client import Client
from progvalve.experiments import FIG3_GAIN_ERRORS, FIG3_SHIFTS_PCT

QUICK = os.environ.get("PROGVALVE_EXAMPLE_QUICK") == "1"  # short runs for the test suite
# the valve errors of the paper's experiment: gain error (fraction), deadband shift (%)
FIG3_VALVES = [
    {"gain_error": g, "deadband_shift_pct": s}
    for g, s in zip(FIG3_GAIN_ERRORS, FIG3_SHIFTS_PCT, strict=True)
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--url",
        default=os.environ.get("PROGVALVE_URL", "http://127.0.0.1:8000"),
        help="base URL of a running progvalve service",
    )
    args = ap.parse_args()

    base = {"profile": "ideal", "duration_s": 3.0 if QUICK else 12.0, "valves": FIG3_VALVES}
    payloads_kg = [0, 25]
    sweep: dict[str, list[Any]] = {"controller": ["arc", "drc"], "payload_kg": payloads_kg}
    with Client(args.url) as api:
        print(f"service {args.url}: version {api.health()['version']}")
        batch = api.create_batch(base, sweep)
        print(f"batch {batch['id']}: {batch['n_runs']} runs queued")
        batch = api.wait_batch(batch["id"])

    print(
        f"{'controller':<10} {'payload_kg':>10} {'status':>8} {'e_final_rad':>12} {'e_rms_rad':>10}"
    )
    final = {}
    for row in batch["table"]:
        final[row["controller"], row["payload_kg"]] = row["e_final_rad"]
        print(
            f"{row['controller']:<10} {row['payload_kg']:>10g} {row['status']:>8} "
            f"{row['e_final_rad']:>12.4g} {row['e_rms_rad']:>10.4g}"
        )
    for payload in payloads_kg:
        ratio = final["drc", payload] / final["arc", payload]
        print(f"DRC / ARC final error at {payload} kg: {ratio:.1f}x")


if __name__ == "__main__":
    main()
