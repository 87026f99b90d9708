"""REST walkthrough: upload demonstrations -> train a coupling model -> plan around an obstacle.

Features shown: multipart upload of NPZ demonstrations, a training job with progress polling,
the model card, a coupled vs. uncoupled plan with its metrics.

Usage::

    python -m server &                      # prints the API URL (and a generated token on first start)
    python examples/rest_client.py --url http://127.0.0.1:8000 --token <token>

The URL and token may also come from ``RDMP_URL`` and ``RDMP_TOKEN``. The demonstrations are made by
the project's synthetic demonstrator (``reactive_dmp.demos.synthetic``). The last line printed is a
JSON summary.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys
import time

import httpx


def npz(demo) -> bytes:  # noqa: ANN001
    from reactive_dmp.demos.io import write_npz

    buf = io.BytesIO()
    write_npz(demo, buf)
    return buf.getvalue()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--url", default=os.environ.get("RDMP_URL", "http://127.0.0.1:8000"))
    p.add_argument("--token", default=os.environ.get("RDMP_TOKEN"), help="API token (default $RDMP_TOKEN)")
    p.add_argument("--demos", type=int, default=3, help="demonstrations per kind (baseline, avoidance)")
    p.add_argument("--max-epochs", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--activate", choices=("never", "always", "if_better"), default="never")
    args = p.parse_args(argv)
    if not args.token:
        p.error("a token is needed: --token or RDMP_TOKEN")

    from reactive_dmp.demos.synthetic import generate_baseline, generate_setting

    baseline = generate_baseline(args.seed, args.demos)
    avoid = generate_setting("sphere", 2, args.seed, args.demos)  # a sphere above the path
    api = f"{args.url.rstrip('/')}/api/v1"
    with httpx.Client(base_url=api, headers={"Authorization": f"Bearer {args.token}"}, timeout=60) as c:
        files = [("files", (f"{d.name}.npz", npz(d), "application/octet-stream")) for d in baseline + avoid]
        r = c.post("/demonstrations", files=files, data={"source": "example"})
        r.raise_for_status()
        print(f"uploaded {len(r.json()['created'])} demonstrations", file=sys.stderr)

        r = c.post("/jobs", json={"settings": [avoid[0].setting], "shapes": ["sphere"], "seed": args.seed,
                                  "max_epochs": args.max_epochs, "restarts": 1, "activate": args.activate,
                                  "name": "example-sphere"})
        r.raise_for_status()
        job = r.json()
        while job["status"] in ("queued", "running"):
            time.sleep(0.25)
            job = c.get(f"/jobs/{job['id']}").json()
            print(f"job {job['id']}: {job['status']} {100 * job['progress']:.0f}%", file=sys.stderr)
        if job["status"] != "succeeded":
            print(f"training failed: {job['error']}", file=sys.stderr)
            return 1
        card = c.get(f"/models/{job['model_id']}").json()
        print(f"model {card['id']} ({card['name']}): unseen benchmark {card['metrics'].get('unseen')}",
              file=sys.stderr)

        scene = {"start": baseline[0].start.tolist(), "goal": baseline[0].goal.tolist(),
                 "obstacles": [avoid[0].obstacles[0].to_dict()], "model_id": job["model_id"], "every": 5}
        r = c.post("/plan", json=scene)
        r.raise_for_status()
        s = r.json()["scenes"][0]
        cm, um = s["coupled"]["metrics"], s["uncoupled"]["metrics"]
        print(f"clearance: coupled {cm['min_clearance']:.3f} m, uncoupled {um['min_clearance']:.3f} m",
              file=sys.stderr)
    print(json.dumps({"job_id": job["id"], "model_id": job["model_id"], "coupled_clearance": cm["min_clearance"],
                      "uncoupled_clearance": um["min_clearance"], "coupled_hit": cm["hit"],
                      "uncoupled_hit": um["hit"]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
