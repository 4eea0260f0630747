"""`bridge serve`, `bridge run`, `bridge record`."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING

from bridge.errors import BridgeError

if TYPE_CHECKING:
    from bridge.policy.interface import Policy
    from bridge.runtime.backends import Backend

SCRIPTED = "scripted"


def load_policy(spec: str) -> Policy:
    """A checkpoint folder -> BridgePolicy; ``scripted`` -> the built-in scripted policy."""
    if spec in (SCRIPTED, SCRIPTED + ":"):
        from bridge.runtime.scripted_policy import ScriptedPolicy

        return ScriptedPolicy()
    path = Path(spec)
    if not path.exists():
        raise BridgeError(f"{spec}: no such checkpoint folder (or pass 'scripted' for the built-in scripted policy)")
    try:
        from bridge.policy import BridgePolicy
    except ImportError as e:
        raise BridgeError(f"cannot load {spec}: bridge.policy.BridgePolicy is not available ({e})") from None
    return BridgePolicy.from_pretrained(path)


ROBOTS = ("franka",)


def make_backend(name: str, seed: int, fixture: str | None = None, rgb: bool = False) -> Backend:
    """``kinematic`` -> the ideal arm; a sim task name -> that task's env, reset with ``seed`` (and ``fixture``)."""
    from bridge.runtime.backends import KinematicBackend, SimBackend

    if name == "kinematic":
        return KinematicBackend()
    options = {"fixture": fixture} if fixture else None
    try:
        from bridge.sim import make_env
    except ImportError as e:
        raise BridgeError(f"the sim is not available: {e}") from None
    try:
        env = make_env(name, obs_mode="rgb" if rgb else "lowdim", seed=seed)
    except (KeyError, ValueError) as e:
        raise BridgeError(f"unknown sim task {name!r}: {e}") from None
    return SimBackend(env, reset_seed=seed, reset_options=options)


def make_robot_backend(robot: str, host: str | None, gripper: bool = True, realtime_kernel: bool = True,
                       dynamics_factor: float = 0.1) -> Backend:
    """``franka`` -> :class:`~bridge.runtime.backends.FrankyBackend` on the arm at ``host`` (its FCI address)."""
    if robot not in ROBOTS:
        raise BridgeError(f"--robot {robot!r}: choose one of {', '.join(ROBOTS)}")
    if not host:
        raise BridgeError(f"--robot {robot} needs --robot-host (the arm's FCI address, e.g. 172.16.0.2)")
    if not 0.0 < dynamics_factor <= 1.0:
        raise BridgeError(f"--dynamics-factor must be in (0, 1], got {dynamics_factor}")
    from bridge.runtime.backends import FrankyBackend

    return FrankyBackend(host, use_gripper=gripper, realtime=realtime_kernel, relative_dynamics_factor=dynamics_factor)


def _backend_for(args, seed: int, rgb: bool = False) -> Backend:
    """The back-end a `bridge run` / `bridge record` invocation asks for (robot, sim task or kinematic)."""
    if args.robot:
        return make_robot_backend(args.robot, args.robot_host, gripper=not args.no_gripper,
                                  realtime_kernel=not args.no_realtime_kernel, dynamics_factor=args.dynamics_factor)
    name = args.sim if hasattr(args, "sim") else (args.task if args.backend in (None, "sim") else args.backend)
    return make_backend(name, seed=seed, fixture=args.fixture, rgb=rgb)


def _workspace(args) -> tuple[list[float], list[float]] | None:
    """``--workspace`` as (low, high), checked before anything connects; None when not given."""
    if not args.workspace:
        return None
    from bridge.control.safety import SafetyConfig

    try:
        v = [float(x) for x in args.workspace.split(",")]
    except ValueError:
        v = []
    if len(v) != 6:
        raise BridgeError(f"--workspace {args.workspace!r}: expected 6 comma-separated numbers "
                          "x_low,y_low,z_low,x_high,y_high,z_high (m, robot base frame)")
    SafetyConfig(workspace_low=v[:3], workspace_high=v[3:])  # its own check: low below high on every axis
    return v[:3], v[3:]


def _safety(args, backend: Backend):
    """The back-end's own safety limits, with the workspace box of ``--workspace`` where given."""
    from dataclasses import replace

    safety = backend.default_safety()
    box = _workspace(args)
    return safety if box is None else replace(safety, workspace_low=box[0], workspace_high=box[1])


def _add_robot_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot-host", default=None, help="the arm's FCI address (with --robot franka)")
    p.add_argument("--no-gripper", action="store_true", help="the arm has no Franka Hand (with --robot)")
    p.add_argument("--no-realtime-kernel", action="store_true",
                   help="do not require a real-time kernel (franky-sim, a development PC; with --robot)")
    p.add_argument("--dynamics-factor", type=float, default=0.1,
                   help="franky's relative_dynamics_factor in (0, 1] (with --robot)")
    p.add_argument("--workspace", default=None, metavar="XL,YL,ZL,XH,YH,ZH",
                   help="safety box for every target (m, base frame); default: the back-end's own")


def _serve(args) -> int:
    from bridge.runtime.server import PolicyServer, ServerConfig

    cfg = ServerConfig(host=args.host, port=args.port, token=args.token,
                       max_message_bytes=int(args.max_message_mb * 1024 * 1024))
    policy = load_policy(args.checkpoint)
    server = PolicyServer(policy, cfg, metadata={"checkpoint": str(args.checkpoint)})
    token = "required" if args.token else "off"
    print(f"bridge serve: {args.checkpoint} on ws://{args.host}:{args.port} (GET /healthz; token {token})", flush=True)
    server.serve_forever()
    return 0


def _trial_log(log: str | None, trial: int, trials: int) -> Path | None:
    if log is None:
        return None
    p = Path(log)
    if p.suffix == ".npz" and trials == 1:
        return p
    return p / f"trial_{trial:03d}.npz"


def _policy_url(args) -> str | None:
    """The server to step: ``--server``, or a ``--policy`` given as a ws:// URL."""
    if args.server:
        return args.server
    if args.policy.startswith(("ws://", "wss://")):
        return args.policy
    return None


def _run(args) -> int:
    from bridge.control.interpolation import InterpolatorConfig
    from bridge.runtime.client import RemotePolicy
    from bridge.runtime.loop import LoopConfig, run_episode
    from bridge.runtime.server import PolicyServer, ServerConfig
    from bridge.runtime.timing import TimingConfig

    server = None
    url = _policy_url(args)
    _workspace(args)
    backend = _backend_for(args, seed=args.seed)  # first: a missing robot or task fails before a server starts
    target = args.sim or f"{args.robot}@{args.robot_host}"
    results = []
    try:
        if url:
            remote = RemotePolicy.connect(url, token=args.token)
        else:  # same client/server path as a robot, on loopback
            server = PolicyServer(load_policy(args.policy), ServerConfig(host="127.0.0.1", port=0)).start()
            remote = RemotePolicy.connect(server.url)
        try:
            for i in range(args.trials):
                if backend is None:
                    backend = _backend_for(args, seed=args.seed + i)
                elif i > 0:  # the same arm for every trial (sim back-ends are made afresh per trial)
                    backend.reset()
                # a real-time back-end keeps streaming while the policy thinks
                cfg = LoopConfig(max_duration_s=args.duration, replan_period_s=args.replan_period,
                                 async_inference=backend.realtime,
                                 timing=TimingConfig(obs_latency_s=args.obs_latency,
                                                     action_latency_s=args.action_latency),
                                 interpolator=InterpolatorConfig(position_mode=args.interpolation),
                                 safety=_safety(args, backend))
                s = run_episode(remote, backend, cfg, log_path=_trial_log(args.log, i, args.trials),
                                seed=args.seed + i,
                                extra_meta={"task": args.sim, "robot": args.robot, "robot_host": args.robot_host,
                                            "seed": args.seed + i, "policy": args.policy, "server": url})
                if not args.robot:
                    backend.close()
                    backend = None
                results.append(s.to_dict())
                print(f"trial {i} ({target}): frames={s.frames} calls={s.policy_calls} "
                      f"support={s.support_fraction:.2f} switches={s.switches} safety={s.safety_counts} "
                      f"step={s.mean_step_ms:.1f} ms outcome={s.outcome}", flush=True)
        finally:
            remote.close()
    finally:
        if backend is not None:
            backend.close()  # the Franka: franky's TorqueStopMotion brings the arm to rest
        if server is not None:
            server.stop()
    if args.json:
        print(json.dumps(results, default=str))
    return 0


def _record(args) -> int:
    from bridge.control.gains import profile
    from bridge.data.schema import EpisodeMeta
    from bridge.runtime.backends import SimBackend
    from bridge.runtime.teleop import ScriptedDevice, SimOperator, record_episode, record_to_buffer

    if args.device != "scripted":
        raise BridgeError(f"device {args.device!r}: only 'scripted' is built in; a real device implements "
                          "bridge.runtime.teleop.PoseDevice.read(t)")
    try:
        gains = profile(args.stiffness or "teleop")
    except ValueError as e:
        raise BridgeError(f"--stiffness: {e}") from None
    policy = None
    if args.takeover is not None:
        if args.role != "support":
            raise BridgeError(f"--takeover records support segments: --role support (got --role {args.role})")
        policy = load_policy(args.takeover)
    out = Path(args.out)
    source = args.robot or args.backend or "sim"
    _workspace(args)
    episodes, metas = [], []
    backend = None
    try:
        for i in range(args.episodes):
            if backend is None:
                backend = _backend_for(args, seed=args.seed + i, rgb=args.rgb)
            else:  # the same arm for every episode
                backend.reset()
            sim = isinstance(backend, SimBackend)
            extra = {"device": args.device, "seed": args.seed + i, "backend": source}
            ep_gains = gains
            if policy is not None:
                handover = _takeover_handover(args, policy, backend, i)
                if handover is None:
                    continue
                extra.update(takeover=True, handover=handover.reason, handover_t=float(handover.t))
                if sim and args.stiffness is None:  # the sim knows the gains its contact phase calls for
                    from bridge.sim.demos import gains_for

                    ep_gains = gains_for(backend.env.task.spec, "support")
            if sim:  # the sim's scripted teleoperator holds the device (from here: a takeover's support part)
                device = SimOperator(backend.env, seed=args.seed + i, kind="support" if policy else "teleop")
            else:
                device = ScriptedDevice.demo_pattern(duration=args.duration)
            ep = record_episode(backend, device, args.duration, gains=ep_gains, safety=_safety(args, backend))
            outcome = backend.outcome()
            fps = round(1.0 / backend.frame_dt, 6)
            if not args.robot:
                backend.close()
                backend = None
            print(f"episode {i}: {len(ep['timestamp'])} frames, outcome={outcome}", flush=True)
            episodes.append(ep)
            extra["outcome"] = outcome
            if args.robot:
                extra["robot_host"] = args.robot_host
            metas.append(EpisodeMeta(source="teleop", role=args.role, task=args.task, fixture=args.fixture,
                                     stiffness=ep_gains.stiffness, damping=ep_gains.damping, fps=fps, extra=extra))
    finally:
        if backend is not None:
            backend.close()  # the Franka: franky's TorqueStopMotion brings the arm to rest
    if not episodes:
        raise BridgeError(f"bridge record: no episode recorded (no handover in {args.episodes}); {out} unchanged")
    n = record_to_buffer(out, episodes, metas)
    print(f"bridge record: wrote {len(episodes)} episode(s) to {out} ({n} in total)")
    return 0


def _takeover_handover(args, policy, backend, i: int):
    """Drive ``policy`` until the handover: the router's switch or the task's phase in the sim, the
    operator's clutch on a robot.  None (and a line saying why) when the rollout ended first."""
    from bridge.runtime.backends import SimBackend
    from bridge.runtime.loop import LoopConfig
    from bridge.runtime.takeover import drive_until_handover, handover_rule
    from bridge.runtime.teleop import ScriptedDevice

    policy.reset(seed=args.seed + i)
    if isinstance(backend, SimBackend):
        rule = handover_rule(policy, args.handover)
    else:  # the operator presses the clutch to take over (the scripted stand-in: its pattern's first engage)
        clutch = ScriptedDevice.demo_pattern(duration=args.duration)
        t0 = backend.get_state().t

        def rule(ep):
            return "clutch" if clutch.read(ep.state.t - t0).engaged else None
    cfg = LoopConfig(max_duration_s=args.duration, replan_period_s=args.replan_period)
    h = drive_until_handover(policy, backend, rule, cfg)
    if h.t is None:
        print(f"episode {i}: no handover ({h.reason}); not recorded", flush=True)
    return h if h.t is not None else None


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("serve", help="serve a policy over openpi's websocket protocol")
    p.add_argument("checkpoint", help="checkpoint folder, or 'scripted' for the built-in scripted policy")
    p.add_argument("--host", default="127.0.0.1", help="bind address (non-loopback requires --token)")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--token", default=None, help="clients must send 'Authorization: Api-Key <token>'")
    p.add_argument("--max-message-mb", type=float, default=8.0)
    p.set_defaults(func=_serve)

    r = subparsers.add_parser("run", help="closed loop in the sim or on a robot through the client/server path")
    where = r.add_mutually_exclusive_group(required=True)
    where.add_argument("--sim", help="sim task (battery, pipe, pulley) or 'kinematic' for a dry run")
    where.add_argument("--robot", choices=ROBOTS, help="a real arm: franka (franky-control; needs --robot-host)")
    r.add_argument("--policy", default=SCRIPTED,
                   help="checkpoint folder, 'scripted', or ws://host:port of a running `bridge serve`")
    r.add_argument("--server", default=None, help="ws://host:port of a running `bridge serve` (overrides --policy)")
    r.add_argument("--token", default=None)
    _add_robot_args(r)
    r.add_argument("--trials", type=int, default=1)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--fixture", default=None)
    r.add_argument("--duration", type=float, default=30.0, help="max episode length (s)")
    r.add_argument("--replan-period", type=float, default=0.2, help="seconds between policy steps")
    r.add_argument("--obs-latency", type=float, default=0.0, help="observation latency to compensate (s)")
    r.add_argument("--action-latency", type=float, default=0.0, help="action latency to compensate (s)")
    r.add_argument("--interpolation", default="linear", choices=["linear", "cubic"])
    r.add_argument("--log", default=None, help="rollout log .npz (one trial) or folder (trial_XXX.npz)")
    r.add_argument("--json", action="store_true", help="print the summaries as JSON")
    r.set_defaults(func=_run)

    c = subparsers.add_parser("record", help="record teleoperated episodes (desired + observed) into a dataset")
    source = c.add_mutually_exclusive_group()
    source.add_argument("--backend", default=None, choices=["sim", "kinematic"], help="default: sim")
    source.add_argument("--robot", choices=ROBOTS, help="a real arm: franka (franky-control; needs --robot-host)")
    _add_robot_args(c)
    c.add_argument("--task", required=True)
    c.add_argument("--out", required=True, help="replay buffer (.zarr dir or .zarr.zip); appended if it exists")
    c.add_argument("--device", default="scripted")
    c.add_argument("--episodes", type=int, default=1)
    c.add_argument("--duration", type=float, default=30.0,
                   help="max seconds per episode (the sim operator may finish earlier)")
    c.add_argument("--role", default="support", choices=["support", "full_teleop"])
    c.add_argument("--stiffness", default=None,
                   help="gain profile: low | teleop | high (default teleop; a sim takeover: the task's support gains)")
    c.add_argument("--takeover", default=None, metavar="CKPT",
                   help="a trained policy drives until the handover, then the operator takes over and the "
                        "segment from there is recorded as support (bridge.runtime.takeover)")
    c.add_argument("--handover", default="auto", choices=["auto", "router", "phase"],
                   help="sim --takeover: the router's switch (auto with a router) or the task's phase; a robot "
                        "hands over at the operator's clutch")
    c.add_argument("--replan-period", type=float, default=0.4, help="--takeover: seconds between policy steps")
    c.add_argument("--fixture", default=None)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--rgb", action="store_true", help="record camera0_rgb")
    c.set_defaults(func=_record)
