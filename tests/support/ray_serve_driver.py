"""Drives deploy/ray_serve.py for tests/e2e/test_ray_serve.py. Run it inside a loopback-only network namespace
(`unshare -n sh -c 'ip link set lo up; exec python ray_serve_driver.py OUT.json'`): it starts Ray and Serve on
127.0.0.1, deploys deploy/ray/serve.yaml's application (its args and deployment options; two replicas), sends
frames from two concurrent WebSocket sessions plus concurrent HTTP posts, scrapes every replica's own /metrics
port, and writes what came back to OUT.json. Assertions live in the test, which runs outside the namespace."""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SERVE_YAML = REPO / "deploy" / "ray" / "serve.yaml"
SPEED = 4.0  # m/s, the speed every frame reports
TARGET_POINTS = [[6.0, 0.0], [14.0, 1.0]]
HTTP_PORT = 8000  # free: the namespace is fresh
METRICS_PORT = 9100  # replica r on this node serves its registry on METRICS_PORT + r
REPLICA_HEADER = "x-bluevla-replica"


def camera(seed: int):
    """A deterministic 512×1024 RGB frame (the tiny backbone's camera); the test rebuilds the same ones."""
    import numpy as np

    return np.random.default_rng(seed).integers(0, 256, (512, 1024, 3), dtype=np.uint8)


def session_seeds(session: int, frames: int) -> list[int]:
    return [1000 * (session + 1) + i for i in range(frames)]


def _ws_session(base: str, session: int, frames: int, mode: str, barrier: threading.Barrier, out: list) -> None:
    from websockets.sync.client import connect

    from bluevla.clients import protocol as P

    with connect(base.replace("http", "ws", 1) + "/v1/ws", max_size=None, open_timeout=60) as ws:
        replica = ws.response.headers.get(REPLICA_HEADER)
        P.unpackb(ws.recv(timeout=60))  # openpi metadata
        barrier.wait(timeout=60)  # both sessions are open before either sends: they run concurrently
        for seed in session_seeds(session, frames):
            ws.send(P.packb(P.observation_to_wire(camera(seed), SPEED, TARGET_POINTS, mode=mode)))
            reply = P.unpackb(ws.recv(timeout=120))
            out.append({"via": "ws", "session": session, "seed": seed, "mode": mode, "replica": replica,
                        **_plain(reply)})


def _http_post(base: str, seed: int, mode: str) -> dict:
    import httpx

    from bluevla.clients import protocol as P

    body = P.packb(P.observation_to_wire(camera(seed), SPEED, TARGET_POINTS, mode=mode))
    r = httpx.post(base + "/v1/act", content=body, timeout=120,
                   headers={"content-type": "application/msgpack", "accept": "application/msgpack"})
    r.raise_for_status()
    return {"via": "http", "session": None, "seed": seed, "mode": mode, "replica": r.headers.get(REPLICA_HEADER),
            **_plain(P.unpackb(r.content))}


def _plain(reply: dict) -> dict:
    import numpy as np

    keep = ("route", "speed_wps", "gate_prob", "language", "mode", "text", "request_id")
    return {k: (np.asarray(reply[k]).tolist() if k in ("route", "speed_wps") else reply.get(k)) for k in keep}


def _frames_answered(port: int) -> float | None:
    import httpx
    from prometheus_client.parser import text_string_to_metric_families

    try:
        text = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=10).text
    except httpx.HTTPError:
        return None
    return sum(s.value for f in text_string_to_metric_families(text) for s in f.samples
               if s.name == "bluevla_frames_total")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("out", type=Path)
    ap.add_argument("--frames", type=int, default=3, help="frames per WebSocket session")
    ap.add_argument("--posts", type=int, default=4, help="concurrent HTTP posts")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override an application arg of serve.yaml (e.g. gate_kind=speed)")
    opts = ap.parse_args()
    sys.path.insert(0, str(REPO))  # `deploy` is importable from the repository root, as for `serve run`

    import ray
    import yaml
    from ray import serve

    t0 = time.monotonic()
    app_cfg = yaml.safe_load(SERVE_YAML.read_text())["applications"][0]
    args = dict(app_cfg["args"]) | dict(kv.split("=", 1) for kv in opts.set)
    deployment_options = {k: v for k, v in app_cfg["deployments"][0].items() if k != "name"}
    ray.init(num_cpus=4, include_dashboard=False, runtime_env={"env_vars": {"HF_HUB_OFFLINE": "1"}})
    try:
        return _deploy_and_drive(opts, app_cfg, args, deployment_options, t0)
    finally:
        serve.shutdown()
        ray.shutdown()


def _deploy_and_drive(opts: argparse.Namespace, app_cfg: dict, args: dict, deployment_options: dict,
                      t0: float) -> int:
    import httpx
    from ray import serve

    from deploy.ray_serve import build_app

    serve.start(http_options={"host": "127.0.0.1", "port": HTTP_PORT})
    t_ray = time.monotonic()
    serve.run(build_app(args, METRICS_PORT, **deployment_options), name=app_cfg["name"],
              route_prefix=app_cfg["route_prefix"])
    t_deployed = time.monotonic()
    base = f"http://127.0.0.1:{HTTP_PORT}"
    ready = httpx.get(base + "/readyz", timeout=30)

    replies: list[dict] = []
    barrier = threading.Barrier(2)
    sessions = [threading.Thread(target=_ws_session, args=(base, s, opts.frames, "direct", barrier, replies))
                for s in range(2)]
    for t in sessions:
        t.start()
    with ThreadPoolExecutor(opts.posts) as pool:
        replies += list(pool.map(lambda seed: _http_post(base, seed, "gate"), range(opts.posts)))
    for t in sessions:
        t.join(timeout=300)
    t_traffic = time.monotonic()

    proxied = httpx.get(base + "/metrics", timeout=10)
    replicas = int(deployment_options.get("num_replicas", 1))
    result = {
        "replicas": replicas,
        "args": args,
        "readyz": ready.status_code,
        "replies": replies,
        "frames_per_replica_port": [_frames_answered(METRICS_PORT + r) for r in range(replicas)],
        "proxied_metrics": {"status": proxied.status_code, "replica": proxied.headers.get(REPLICA_HEADER),
                            "has_frames": "bluevla_frames_total" in proxied.text},
        "seconds": {"ray_start": t_ray - t0, "deploy": t_deployed - t_ray, "traffic": t_traffic - t_deployed},
    }
    opts.out.write_text(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
