"""Server round-trip overhead on loopback vs a direct in-process policy step, side by side.

    python benchmarks/runtime_server.py [--n 300] [--image 96]

Rows: the scripted policy (no network: the pure transport cost) with a low-dim frame, with a
window, and with a camera frame of --image px; each through (a) a direct call, (b) our
PolicyClient, (c) openpi-client's WebsocketClientPolicy.  Median and p95 in milliseconds, and the
overhead of (b)/(c) over (a).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np


def frame(k: int, image: int | None = None) -> dict:
    f = {"robot0_eef_pos": np.array([0.4 + 1e-4 * k, 0.0, 0.3], np.float32),
         "robot0_eef_rot_axis_angle": np.array([np.pi, 0.0, 0.0], np.float32),
         "robot0_gripper_width": np.array([0.08], np.float32),
         "robot0_eef_force": np.zeros(3, np.float32),
         "timestamp": k / 30.0}
    if image:
        f["camera0_rgb"] = np.random.default_rng(k).integers(0, 255, (image, image, 3), dtype=np.uint8)
    return f


def timeit(fns: list, n: int) -> list[tuple[float, float]]:
    """Median and p95 (ms) of each function, called in turn within every iteration (in a rotating
    order) so that all variants see the same machine load and none always follows another."""
    for k in range(10):  # warm-up
        for fn in fns:
            fn(k)
    ts: list[list[float]] = [[] for _ in fns]
    for k in range(n):
        for r in range(len(fns)):
            j = (k + r) % len(fns)
            t0 = time.perf_counter()
            fns[j](10 + k)
            ts[j].append((time.perf_counter() - t0) * 1000.0)
    out = []
    for t in ts:
        t.sort()
        out.append((statistics.median(t), t[int(0.95 * (len(t) - 1))]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=300)
    ap.add_argument("--image", type=int, default=96)
    ap.add_argument("--ckpt", default=None, help="also time a BridgePolicy checkpoint (window requests)")
    args = ap.parse_args()

    try:
        from openpi_client.websocket_client_policy import WebsocketClientPolicy
    except ImportError:  # openpi-client is optional: its column is then empty
        WebsocketClientPolicy = None

    from bridge.runtime.client import PolicyClient
    from bridge.runtime.history import ObsHistory
    from bridge.runtime.scripted_policy import ScriptedPolicy
    from bridge.runtime.server import PolicyServer, ServerConfig, Session

    policy = ScriptedPolicy()
    rows = []
    with PolicyServer(ScriptedPolicy(), ServerConfig(port=0)) as srv:
        ours = PolicyClient(srv.url, port=None)
        theirs = WebsocketClientPolicy("127.0.0.1", srv.port) if WebsocketClientPolicy else None
        for label, image in (("low-dim frame", None), (f"frame + {args.image}px rgb", args.image)):
            session = Session(policy, ObsHistory().config)  # the server's own per-request work, in process
            hist = ObsHistory()

            def direct(k, image=image, hist=hist):
                f = frame(k, image)
                t = hist.push(f)
                policy.step(hist.window(), t)

            def in_process_session(k, image=image, session=session):
                session.handle(frame(k, image))

            def via_ours(k, image=image):
                ours.infer(frame(k + 10_000 * (1 + bool(image)), image))

            def via_openpi(k, image=image):
                theirs.infer(frame(k + 20_000 * (1 + bool(image)), image))

            ours.reset()
            nan = (float("nan"), float("nan"))
            if theirs is not None:
                theirs.infer({"reset": True})
                d, s, o, p = timeit([direct, in_process_session, via_ours, via_openpi], args.n)
            else:
                (d, s, o), p = timeit([direct, in_process_session, via_ours], args.n), nan
            rows.append((label, d, s, o, p))
        ours.close()

    if args.ckpt:
        import torch

        from bridge.runtime.cli import load_policy
        from bridge.runtime.client import RemotePolicy
        from bridge.runtime.server import fork_policy

        torch.set_num_threads(1)
        bp = load_policy(args.ckpt)
        local = fork_policy(bp)
        local.reset(seed=0)
        h = ObsHistory()
        scene_dim = int(getattr(bp.cfg.encoder, "scene_dim", 0))

        def win(k):
            f = frame(k)
            if scene_dim:
                f["scene_state"] = np.zeros(scene_dim, np.float32)
            t = h.push(f)
            return h.window(), t

        with PolicyServer(bp, ServerConfig(port=0)) as srv:
            remote = RemotePolicy.connect(srv.url)
            remote.reset(seed=0)
            n = max(30, args.n // 5)
            hr = ObsHistory()

            def remote_step(k):
                f = frame(k + 10_000)
                if scene_dim:
                    f["scene_state"] = np.zeros(scene_dim, np.float32)
                t = hr.push(f)
                remote.step(hr.window(), t)

            d, o = timeit([lambda k: local.step(*win(k)), remote_step], n)
            rows.append(("BridgePolicy window", d, (float("nan"), float("nan")), o, (float("nan"), float("nan"))))
            remote.close()

    print(f"server round trip on loopback, scripted policy, n={args.n} (ms: median / p95)")
    print(f"{'payload':<22}{'direct step':>16}{'server logic':>16}{'PolicyClient':>16}{'openpi-client':>16}"
          f"{'overhead ours':>15}{'overhead openpi':>17}")
    for label, d, s, o, p in rows:
        fmt = lambda x: f"{x[0]:.3f} / {x[1]:.3f}"  # noqa: E731
        print(f"{label:<22}{fmt(d):>16}{fmt(s):>16}{fmt(o):>16}{fmt(p):>16}"
              f"{o[0] - d[0]:>12.3f} ms{p[0] - d[0]:>14.3f} ms")
    print("overhead = median round trip - median direct step (encode + websocket + decode + thread hand-off)")


if __name__ == "__main__":
    main()
