"""The pilot's view: frame time and state-to-frame latency, ``python -m benchmarks.pilot_view --json``.

Three ways to show a pilot the drone and the gates, measured on the same states (a recorded lap of
the tiny loop, replayed through the simulator and the human controller's stick file):

- ``pygame``: controllers.human.view.PilotView, in-process software rendering of the projected
  wireframe (chase and first-person cameras), headless with ``SDL_VIDEODRIVER=dummy`` (every pixel
  drawn, nothing shown). Latency = from handing the view a state to ``display.flip`` returning: the
  frame is presented (on a real display a compositor may add up to one refresh).
- ``foxglove``: foxglove-sdk's WebSocket server on 127.0.0.1 and a WebSocket client (aiohttp) in this
  process subscribed to ``/drone/pose``; latency = from ``log`` to the message reaching the client. The
  Foxglove app draws after that (its render loop at the display's refresh), so this is a lower bound.
- ``rerun``: ``rr.log`` of the drone's transform into a memory recording, then ``flush``; latency =
  the time until the SDK has handed the data on. The viewer (another process) decodes and draws
  later, so this too is a lower bound.

- ``pygame-session``: the flight loop's own order at 100 Hz paced to the wall clock — the human
  controller's ``act`` on the recorded sticks, the simulator's step, then ``HumanPilot.present``
  (the view, as workers.flight calls it); latency = from the step returning the new state to the
  frame presented; frames per second = frames drawn over the session's wall time.

One JSON line per method and camera (frames, P50 / P99 / max milliseconds, frames per second it
could sustain), with the code version, machine and load (benchmarks.context).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import struct
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks.context import emit

REPO_ROOT = Path(__file__).resolve().parents[1]
TRACK = REPO_ROOT / "tests" / "data" / "tiny_loop.yaml"
STICKS = REPO_ROOT / "tests" / "data" / "tiny_loop_sticks.csv"


def states(frames: int):
    """(p [F, 3], world_from_body [F, 3, 3], v [F, 3], next_gate [F]) of the recorded lap, at 100 Hz."""
    import torch

    from controllers.base import ControllerInput
    from controllers.human.controller import HumanPilot
    from controllers.human.profile import load_profile
    from controllers.human.sticks import ScriptedSticks
    from sim.config import RacingConfig
    from sim.env import RacingEnv
    from sim.quadrotor import rotation_matrix

    torch.set_num_threads(1)
    env = RacingEnv(RacingConfig(track=str(TRACK), laps=1, max_time_s=60.0, physics={"control_hz": 100.0}), num_envs=1, seed=0)
    pilot = HumanPilot(env, load_profile(REPO_ROOT / "examples" / "pilots" / "gamepad.yaml"), ScriptedSticks(STICKS, on_end="hold"))
    obs = env.reset(seed=0)
    out = []
    for _ in range(frames):
        s = env.state
        out.append((s.p_world_m[0].double().numpy().copy(), rotation_matrix(s.q_world_from_body_xyzw[:1])[0].double().numpy(),
                    s.v_world_mps[0].double().numpy().copy(), int(env.next_gate[0])))
        result = env.step(pilot.act(ControllerInput(obs, env.state, env.next_gate, env.t_s)))
        obs = result.observation
        if bool(result.terminated[0] | result.truncated[0]):
            obs = env.reset(seed=0)
    return out, env.track


def summary(name: str, latencies_s: list[float], **extra) -> dict:
    ms = np.asarray(latencies_s) * 1e3
    return {"benchmark": "pilot_view", "method": name, "frames": len(ms), "p50_ms": round(float(np.percentile(ms, 50)), 3),
            "p99_ms": round(float(np.percentile(ms, 99)), 3), "max_ms": round(float(ms.max()), 3),
            "sustainable_fps": round(1e3 / float(np.percentile(ms, 50)), 1), **extra}


def bench_pygame(samples, track, camera: str, width: int, height: int) -> dict:
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    from controllers.human.config import ViewParams
    from controllers.human.view import PilotView

    view = PilotView(track.corners_world_m.numpy(), track.arena_min_m.numpy(), track.arena_max_m.numpy(),
                     ViewParams(camera=camera, width_px=width, height_px=height))
    latencies = []
    for p, r, v, gate in samples:
        started = time.perf_counter()  # the state is handed over now
        view.show(p, r, v, gate, hud="bench")
        latencies.append(time.perf_counter() - started)
    view.close()
    return summary("pygame", latencies, camera=camera, width_px=width, height_px=height,
                   video_driver=os.environ.get("SDL_VIDEODRIVER", ""))


def bench_session(track_path: Path, camera: str, width: int, height: int, steps: int, *, view_on: bool = True) -> dict:
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    import torch

    from controllers.base import ControllerInput
    from controllers.human.config import ViewParams
    from controllers.human.controller import HumanPilot
    from controllers.human.profile import load_profile
    from controllers.human.sticks import ScriptedSticks
    from controllers.human.view import PilotView
    from sim.config import RacingConfig
    from sim.env import RacingEnv

    torch.set_num_threads(1)
    env = RacingEnv(RacingConfig(track=str(track_path), laps=1, max_time_s=60.0, physics={"control_hz": 100.0}), num_envs=1, seed=0)
    track = env.track
    view = PilotView(track.corners_world_m.numpy(), track.arena_min_m.numpy(), track.arena_max_m.numpy(),
                     ViewParams(camera=camera, width_px=width, height_px=height)) if view_on else None
    pilot = HumanPilot(env, load_profile(REPO_ROOT / "examples" / "pilots" / "gamepad.yaml"),
                       ScriptedSticks(STICKS, on_end="hold"), view=view)
    obs = env.reset(seed=0)
    period_s, latencies, misses = 0.01, [], 0
    started = deadline = time.perf_counter()
    for _ in range(steps):
        result = env.step(pilot.act(ControllerInput(obs, env.state, env.next_gate, env.t_s)))
        obs = result.observation
        state_at = time.perf_counter()
        frames = view.frames if view_on else 0
        pilot.present(ControllerInput(obs, env.state, env.next_gate, env.t_s))
        if view_on and view.frames > frames:
            latencies.append(time.perf_counter() - state_at)
        if bool(result.terminated[0] | result.truncated[0]):
            obs = env.reset(seed=0)
        deadline += period_s
        late = time.perf_counter() - deadline
        if late > 0:
            misses += 1
        else:
            time.sleep(-late)
    wall_s = time.perf_counter() - started
    pilot.close()
    if not view_on:
        return {"benchmark": "pilot_view", "method": "no-view-session", "control_hz": 100.0, "steps": steps,
                "deadline_misses": misses, "wall_s": round(wall_s, 3)}
    line = summary("pygame-session", latencies, camera=camera, width_px=width, height_px=height, control_hz=100.0,
                   steps=steps, deadline_misses=misses, wall_s=round(wall_s, 3))
    line["fps"] = round(len(latencies) / wall_s, 1)
    return line


def bench_foxglove(samples, port: int) -> dict:
    import aiohttp
    import foxglove
    from foxglove.channels import PoseInFrameChannel
    from foxglove.messages import Pose, PoseInFrame, Quaternion, Timestamp, Vector3

    server = foxglove.start_server(host="127.0.0.1", port=port, name="pilot-view-bench")
    channel = PoseInFrameChannel("/drone/pose")
    received: dict[int, float] = {}
    subscribed, done = threading.Event(), threading.Event()

    async def client() -> None:
        async with aiohttp.ClientSession() as session, session.ws_connect(
                f"ws://127.0.0.1:{port}", protocols=["foxglove.sdk.v1", "foxglove.websocket.v1"]) as ws:
            async for message in ws:
                if message.type == aiohttp.WSMsgType.TEXT:
                    data = json.loads(message.data)
                    if data.get("op") == "advertise":
                        for ch in data["channels"]:
                            if ch["topic"] == "/drone/pose":
                                await ws.send_str(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": ch["id"]}]}))
                                subscribed.set()
                elif message.type == aiohttp.WSMsgType.BINARY and message.data[0] == 1:
                    log_time_ns = struct.unpack_from("<Q", message.data, 5)[0]
                    received[log_time_ns] = time.perf_counter()
                    if done.is_set() and len(received) >= len(samples):
                        return

    thread = threading.Thread(target=lambda: asyncio.run(client()), daemon=True)
    thread.start()
    if not subscribed.wait(10):
        server.stop()
        raise RuntimeError("the WebSocket client did not subscribe")
    time.sleep(0.2)  # the server registers the subscription
    sent: dict[int, float] = {}
    for k, (p, _r, _v, _gate) in enumerate(samples):
        stamp = 1_000_000 + k
        sent[stamp] = time.perf_counter()
        channel.log(PoseInFrame(timestamp=Timestamp(sec=0, nsec=k), frame_id="world",
                                pose=Pose(position=Vector3(x=p[0], y=p[1], z=p[2]), orientation=Quaternion(x=0, y=0, z=0, w=1))),
                    log_time=stamp)
        time.sleep(0.01)  # at the control rate, as the flight loop would log
    done.set()
    thread.join(5)
    server.stop()
    latencies = [received[s] - sent[s] for s in sent if s in received]
    return summary("foxglove", latencies, lost=len(sent) - len(latencies), note="log -> WebSocket client; the app renders later")


def bench_rerun(samples) -> dict:
    import rerun as rr

    stream = rr.RecordingStream("pilot-view-bench")
    memory = stream.memory_recording()
    latencies = []
    for p, r, _v, _gate in samples:
        started = time.perf_counter()
        stream.log("world/drone", rr.Transform3D(translation=p, mat3x3=r))
        stream.flush()
        latencies.append(time.perf_counter() - started)
    del memory
    return summary("rerun", latencies, note="log + flush into a memory sink; the viewer decodes and draws later")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="JSON lines (the only output format)")
    parser.add_argument("--frames", type=int, default=600)
    parser.add_argument("--width", type=int, default=960)
    parser.add_argument("--height", type=int, default=540)
    parser.add_argument("--methods", default="pygame,pygame-session,foxglove,rerun")
    args = parser.parse_args(argv)
    samples, track = states(args.frames)
    methods = args.methods.split(",")
    if "pygame" in methods:
        for camera in ("chase", "fpv"):
            emit(bench_pygame(samples, track, camera, args.width, args.height))
    if "pygame-session" in methods:
        emit(bench_session(TRACK, "chase", args.width, args.height, args.frames, view_on=False))  # the loop alone
        emit(bench_session(TRACK, "chase", args.width, args.height, args.frames))
    if "foxglove" in methods:
        from tests.processes import free_ports

        emit(bench_foxglove(samples, free_ports(1)[0]))
    if "rerun" in methods:
        emit(bench_rerun(samples))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
