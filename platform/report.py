"""``python -m platform.report EXPERIMENT_ID --out DIR``: the study's figures for any experiment.

Writes PNG figures (matplotlib, Agg) and a summary page, ``report.md`` and ``report.html`` (the
figures embedded), from the index and, for a trained policy, its checkpoint:

- ``trajectories.png``: top-down view of every evaluated rollout per controller x model with the
  gates drawn, and a side view (x-z) of the same flights (the split-S seen from the side);
- the lap-time and success-rate table per controller x model;
- ``signals.png``: speed, acceleration, battery voltage and throttle over time for chosen
  rollouts (default: the fastest lap's rollout of each controller), throttle saturation shaded
  and the voltage drop marked;
- ``value.png``: the critic's value over an x-y sweep of hover states in front of a gate, for
  each trained policy of the experiment, and the contouring MPC's negative horizon cost over the same states
- the pilot comparison table (best lap, best three consecutive laps, max speed) when the
  experiment has flight sessions or imported flights.
"""

from __future__ import annotations

import argparse
import base64
import math
import sys
import time
from dataclasses import dataclass, field
from html import escape as html_escape
from pathlib import Path

import numpy as np
from rich.console import Console

from datasets.catalog import connect, run_query
from datasets.reader import read_track
from datasets.storage import check_id
from platform import cli
from platform.storage import indexed_root, log_file, open_storage
from sim.errors import BadInputError
from sim.track import TrackSpec

G_MPS2 = 9.81
SATURATED = 0.99


@dataclass
class Report:
    out: Path
    figures: list[tuple[str, str, Path]] = field(default_factory=list)  # title, caption, file
    tables: list[tuple[str, list[str], list[list[str]]]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def _q(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _gate_segments(track: TrackSpec) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per gate: centre, the opening's left-right endpoints (top-down) and bottom-top (side)."""
    out = []
    half = track.gate.opening_m / 2
    for gate in track.gates:
        yaw = math.radians(gate.heading_deg)
        left = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
        c = np.array(gate.center_m)
        out.append((c, np.stack([c - half * left, c + half * left]), np.stack([c - [0, 0, half], c + [0, 0, half]])))
    return out


def trajectories(report: Report, con, exp: str, track: TrackSpec | None, step_stride: int) -> None:  # noqa: ANN001
    plt = _plt()
    groups = run_query(con, f"SELECT DISTINCT controller, model FROM rollouts WHERE experiment_id = {_q(exp)} "
                            f"AND kind IN ('evaluate', 'flight', 'import') ORDER BY ALL").to_pylist()
    if not groups:
        report.notes.append("No evaluated rollouts: no trajectory figure.")
        return
    data = run_query(con, f"""
        SELECT controller, model, run_id, rollout_id, px_m, py_m, pz_m, speed_mps FROM telemetry
        WHERE experiment_id = {_q(exp)} AND step % {step_stride} = 0 ORDER BY run_id, rollout_id, t_ns""")
    cols = {name: data.column(name).to_numpy(zero_copy_only=False) for name in data.column_names}
    key = np.char.add(np.char.add(cols["run_id"].astype(str), "/"), cols["rollout_id"].astype(str))
    fig, axes = plt.subplots(2, len(groups), figsize=(5.5 * len(groups), 9), squeeze=False)
    gates = _gate_segments(track) if track is not None else []
    for col, g in enumerate(groups):
        top, side = axes[0, col], axes[1, col]
        mask = (cols["controller"] == g["controller"]) & (cols["model"] == g["model"])
        for rollout in np.unique(key[mask]):
            sel = mask & (key == rollout)
            top.plot(cols["px_m"][sel], cols["py_m"][sel], lw=0.6, alpha=0.5, color="tab:blue")
            side.plot(cols["px_m"][sel], cols["pz_m"][sel], lw=0.6, alpha=0.5, color="tab:blue")
        for i, (c, lr, bt) in enumerate(gates):
            top.plot(lr[:, 0], lr[:, 1], color="black", lw=2.5)
            top.annotate(str(i + 1), c[:2], textcoords="offset points", xytext=(4, 4), fontsize=8)
            side.plot(bt[:, 0], bt[:, 2], color="black", lw=2.5)
        n = len(np.unique(key[mask]))
        top.set_title(f"{g['controller']} / {g['model']}: {n} rollouts, top view")
        top.set_xlabel("x (m)")
        top.set_ylabel("y (m)")
        top.set_aspect("equal", adjustable="datalim")
        side.set_title("side view (x-z)")
        side.set_xlabel("x (m)")
        side.set_ylabel("z (m)")
        side.set_aspect("equal", adjustable="datalim")
        top.plot([], [], color="tab:blue", label="rollouts")
        top.plot([], [], color="black", lw=2.5, label="gates (opening)")
        top.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    path = report.out / "trajectories.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    report.figures.append(("Trajectories", "Every evaluated rollout, per controller and model; gates as black bars.", path))


def comparison_table(report: Report, con, exp: str) -> None:  # noqa: ANN001
    rows = run_query(con, f"""
        WITH r AS (SELECT controller, model, count(*) AS n, avg(success::int) AS success
                   FROM rollouts WHERE experiment_id = {_q(exp)} AND kind IN ('evaluate', 'flight', 'import')
                   GROUP BY ALL),
             l AS (SELECT controller, model, avg(lap_time_s) AS mean_s, stddev_pop(lap_time_s) AS std_s,
                          min(lap_time_s) AS best_s, max(max_speed_kmh) AS vmax
                   FROM laps WHERE experiment_id = {_q(exp)} AND complete GROUP BY ALL)
        SELECT r.*, l.mean_s, l.std_s, l.best_s, l.vmax FROM r LEFT JOIN l USING (controller, model)
        ORDER BY controller, model""").to_pylist()
    if not rows:
        return
    fmt = lambda v, spec: "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)  # noqa: E731
    report.tables.append(("Lap time and success rate per controller x model",
                          ["controller", "model", "success", "lap time (s)", "best lap (s)", "max speed (km/h)", "n"],
                          [[r["controller"], r["model"], f"{r['success']:.0%}",
                            f"{fmt(r['mean_s'], '.2f')} ± {fmt(r['std_s'], '.2f')}" if r["mean_s"] is not None else "-",
                            fmt(r["best_s"], ".2f"), fmt(r["vmax"], ".1f"), str(r["n"])] for r in rows]))


def signals(report: Report, con, exp: str, rollouts: list[str] | None) -> None:  # noqa: ANN001
    plt = _plt()
    if rollouts:
        chosen = [tuple(r.split("/", 1)) if "/" in r else (None, r) for r in rollouts]
    else:  # the rollout of each controller's fastest complete lap
        best = run_query(con, f"""
            SELECT controller, arg_min(run_id, lap_time_s) AS run_id, arg_min(rollout_id, lap_time_s) AS rollout_id
            FROM laps WHERE experiment_id = {_q(exp)} AND complete AND lap_time_s IS NOT NULL GROUP BY controller
            ORDER BY controller""").to_pylist()
        chosen = [(b["run_id"], b["rollout_id"]) for b in best]
    if not chosen:
        report.notes.append("No completed laps: no signals figure.")
        return
    fig, axes = plt.subplots(4, 1, figsize=(10, 11), sharex=True)
    for run_id, rollout_id in chosen:
        where = f"experiment_id = {_q(exp)} AND rollout_id = {_q(rollout_id)}" + (f" AND run_id = {_q(run_id)}" if run_id else "")
        t = run_query(con, f"""SELECT controller, t_ns, vx_mps, vy_mps, vz_mps, speed_mps, voltage_v,
                                      throttle0, throttle1, throttle2, throttle3
                               FROM telemetry WHERE {where} ORDER BY t_ns""")
        if t.num_rows < 3:
            report.notes.append(f"rollout {rollout_id}: no telemetry.")
            continue
        c = {name: t.column(name).to_numpy(zero_copy_only=False) for name in t.column_names}
        label = f"{c['controller'][0]} {rollout_id}"
        time_s = (c["t_ns"] - c["t_ns"][0]) * 1e-9
        v = np.stack([c["vx_mps"], c["vy_mps"], c["vz_mps"]], -1).astype(float)
        dt = np.diff(time_s).clip(min=1e-6)
        accel = np.linalg.norm(np.diff(v, axis=0), axis=-1) / dt / G_MPS2
        accel = np.convolve(accel, np.ones(5) / 5, mode="same")  # a 50 ms moving average
        throttle = np.stack([c[f"throttle{i}"] for i in range(4)], -1).astype(float)
        line = axes[0].plot(time_s, c["speed_mps"] * 3.6, label=label)[0]
        axes[1].plot(time_s[1:], accel, color=line.get_color())
        voltage = c["voltage_v"].astype(float)
        if np.isfinite(voltage).any():
            axes[2].plot(time_s, voltage, color=line.get_color())
            drop = np.nanmax(voltage) - np.nanmin(voltage)
            at = int(np.nanargmin(voltage))
            axes[2].annotate(f"drop {drop:.2f} V", (time_s[at], voltage[at]), textcoords="offset points", xytext=(5, -12),
                             fontsize=8, color=line.get_color())
        axes[3].plot(time_s, throttle.max(-1), color=line.get_color(), lw=0.8)
        saturated = throttle.max(-1) >= SATURATED
        axes[3].fill_between(time_s, 0, 1, where=saturated, color=line.get_color(), alpha=0.15, step="mid",
                             transform=axes[3].get_xaxis_transform())
    if not any(line.get_xydata().size for line in axes[2].get_lines()):
        axes[2].text(0.5, 0.5, "no battery in this model (nominal): voltage not simulated", ha="center", va="center",
                     transform=axes[2].transAxes)
    axes[0].set_ylabel("speed (km/h)")
    axes[0].legend(fontsize=8)
    axes[1].set_ylabel("acceleration (g)")
    axes[2].set_ylabel("battery voltage (V)")
    axes[3].set_ylabel("max motor throttle")
    axes[3].set_ylim(0, 1.05)
    axes[3].axhline(SATURATED, color="grey", ls="--", lw=0.8, label="saturation (>= 99 %), shaded")
    axes[3].legend(fontsize=8)
    axes[3].set_xlabel("time since the rollout's start (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    path = report.out / "signals.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    report.figures.append(("Signals", "Speed, acceleration, battery voltage and throttle of the chosen rollouts; "
                           "shaded where a motor is at >= 99 % throttle.", path))


def value_figure(report: Report, root: Path, exp: str, gate_index: int) -> None:
    checkpoints = sorted((root / "checkpoints" / exp).glob("*/checkpoint.pt"))
    if not checkpoints:
        return
    import torch

    from controllers.rl import checkpoint as ckpt
    from sim.env import RacingEnv
    from sim.quadrotor import hover_state, quat_from_yaw
    from sim.track import TrackGeometry, load_track

    plt = _plt()
    fig, axes = plt.subplots(1, min(len(checkpoints), 3) + 1, figsize=(5.2 * (min(len(checkpoints), 3) + 1), 4.6),
                             squeeze=False)
    for ax, path in zip(axes[0], checkpoints[:3], strict=False):
        model, config = ckpt.load_policy(path)
        track = TrackGeometry.from_spec(load_track(config.env.track))
        gate = gate_index % track.num_gates
        c = track.center_world_m[gate]
        forward = track.world_from_gate[gate][:, 0]
        left = track.world_from_gate[gate][:, 1]
        along, across = np.linspace(-6.0, 0.5, 66), np.linspace(-4.0, 4.0, 81)
        a, b = np.meshgrid(along, across, indexing="ij")
        points = c + torch.tensor(a.reshape(-1, 1)) * forward + torch.tensor(b.reshape(-1, 1)) * left
        n = points.shape[0]
        sweep = RacingEnv(config.env, num_envs=n)
        sweep.reset()
        yaw = torch.full((n,), math.atan2(float(forward[1]), float(forward[0])), dtype=sweep.dtype)
        state = hover_state(sweep.params, points.to(sweep.dtype), yaw, history=sweep.history)
        sweep.state = state._replace(q_world_from_body_xyzw=quat_from_yaw(yaw))
        sweep.race = sweep.race._replace(next_gate=torch.full((n,), gate, dtype=torch.long))
        with torch.no_grad():
            value = model.critic_net(sweep.observe()).reshape(a.shape).numpy()
        world = points.numpy().reshape(*a.shape, 3)
        mesh = ax.pcolormesh(world[..., 0], world[..., 1], value, shading="auto", cmap="viridis")
        fig.colorbar(mesh, ax=ax, label="critic value")
        ax.plot(*(np.stack([c - 0.75 * left, c + 0.75 * left])[:, :2].T), color="white", lw=3)
        ax.set_title(f"{path.parent.name}: value of hovering before gate {gate + 1}")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal")
    last = axes[0][-1]
    _, config = ckpt.load_policy(checkpoints[0])
    track_spec = load_track(config.env.track)
    reference = _fastest_reference(root / "references", track_spec.name, config.env.drone)
    if reference is None:
        last.text(0.5, 0.5, f"negative MPC cost:\nno reference planned for {track_spec.name}\n(an evaluation with an "
                  "mpc or mpcc\ncontroller plans one)", ha="center", va="center", transform=last.transAxes)
        last.set_axis_off()
    else:
        from sim.drone import load_drone

        track = TrackGeometry.from_spec(track_spec)
        gate = gate_index % track.num_gates
        along, across = np.linspace(-6.0, 0.5, 14), np.linspace(-4.0, 4.0, 17)
        world, cost = mpc_cost_grid(reference, track, load_drone(config.env.drone), gate, along, across)
        mesh = last.pcolormesh(world[..., 0], world[..., 1], -cost, shading="auto", cmap="viridis")
        fig.colorbar(mesh, ax=last, label="negative MPCC cost")
        c, left = track.center_world_m[gate].numpy(), track.world_from_gate[gate][:, 1].numpy()
        last.plot(*(np.stack([c - 0.75 * left, c + 0.75 * left])[:, :2].T), color="white", lw=3)
        last.set_title(f"MPCC: negative cost of hovering before gate {gate + 1}")
        last.set_xlabel("x (m)")
        last.set_ylabel("y (m)")
        last.set_aspect("equal")
    fig.tight_layout()
    out = report.out / "value.png"
    fig.savefig(out, dpi=110)
    plt.close(fig)
    report.figures.append(("Value function", f"The critic's value of hover states in front of gate {gate_index + 1} "
                           "(level, facing the gate), per trained policy, and beside them the negative cost of the contouring MPC's "
                           "optimised horizon from the same states (on the fastest reference planned for the track).", out))


def _fastest_reference(references: Path, track: str, drone: str):  # noqa: ANN202 - a Reference or None
    """The planned reference of ``track`` and ``drone`` with the fastest periodic lap under ``references``."""
    from controllers.oc.reference import Reference
    from sim.errors import BadInputError

    best = None
    for path in sorted(references.glob("*.npz")) if references.is_dir() else []:
        try:
            ref = Reference.load(path)
        except (BadInputError, OSError, ValueError, KeyError):
            continue
        if ref.meta.get("track") == track and ref.meta.get("drone") == drone and (best is None or ref.lap_time_s < best.lap_time_s):
            best = ref
    return best


def mpc_cost_grid(reference, track, drone, gate: int, along_m: np.ndarray, across_m: np.ndarray):  # noqa: ANN001, ANN201
    """World positions [A, C, 3] and the contouring MPC's optimised horizon cost [A, C] of level hover
    states facing gate ``gate``, ``along_m`` before (negative) or after its plane and ``across_m`` to its left."""
    from controllers.oc.config import MPCCConfig
    from controllers.oc.model import quat_from_z_yaw
    from controllers.oc.mpc import ContouringMPC

    mpcc = ContouringMPC(track, drone, reference, MPCCConfig(horizon_nodes=20))
    c = track.center_world_m[gate].double().numpy()
    forward, left = track.world_from_gate[gate][:, 0].double().numpy(), track.world_from_gate[gate][:, 1].double().numpy()
    q = quat_from_z_yaw(np.array([0.0, 0.0, 1.0]), math.atan2(forward[1], forward[0]))
    hover = mpcc.model.mass_kg * 9.81 / 4
    gate_s = mpcc.gate_s[gate] if gate < len(mpcc.gate_s) else None
    world = c + along_m[:, None, None] * forward + across_m[None, :, None] * left
    cost = np.full(world.shape[:2], np.nan)
    for i in range(world.shape[0]):
        for j in range(world.shape[1]):
            x0 = np.concatenate((world[i, j], np.zeros(3), q, np.zeros(3), np.full(4, hover)))
            cost[i, j] = mpcc.horizon_cost(x0, None if gate_s is None else gate_s - 7.0)
    return world, cost


def pilot_table(report: Report, con, exp: str) -> None:  # noqa: ANN001
    kinds = run_query(con, f"SELECT DISTINCT kind FROM rollouts WHERE experiment_id = {_q(exp)}").column("kind").to_pylist()
    if not {"flight", "import"} & set(kinds):
        return
    rows = run_query(con, f"""SELECT * FROM pilot_comparison WHERE (track, pilot) IN
                              (SELECT DISTINCT track, pilot FROM rollouts WHERE experiment_id = {_q(exp)})
                              ORDER BY best_lap_s NULLS LAST""").to_pylist()
    if rows:
        names = list(rows[0])
        report.tables.append(("Pilot comparison (every session of these pilots on this track)", names,
                              [[_fmt(r[k]) for k in names] for r in rows]))


def _fmt(value: object) -> str:
    if isinstance(value, float):
        return "-" if math.isnan(value) else f"{value:.2f}"
    return "-" if value is None else str(value)


def _md(text: object) -> str:
    """A value in a Markdown table cell or line: pipes, HTML and newlines made inert."""
    return html_escape(str(text), quote=False).replace("|", "\\|").replace("\n", " ")


def write_pages(report: Report, exp: str) -> tuple[Path, Path]:
    """``report.md`` and ``report.html``; every logged value (names, ids, notes) escaped."""
    def e(text):
        return html_escape(str(text), quote=True)
    md = [f"# Experiment {_md(exp)}", "", f"Generated {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.", ""]
    html = [f"<html><head><meta charset='utf-8'><title>{e(exp)}</title><style>body{{font-family:sans-serif;max-width:1200px;"
            "margin:auto}} table{{border-collapse:collapse}} td,th{{border:1px solid #999;padding:3px 8px}}</style>"
            f"</head><body><h1>Experiment {e(exp)}</h1>"]
    for title, header, rows in report.tables:
        md += [f"## {_md(title)}", "", "| " + " | ".join(map(_md, header)) + " |", "|" + "---|" * len(header)]
        md += ["| " + " | ".join(map(_md, r)) + " |" for r in rows] + [""]
        html.append(f"<h2>{e(title)}</h2><table><tr>" + "".join(f"<th>{e(h)}</th>" for h in header) + "</tr>"
                    + "".join("<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>" for r in rows) + "</table>")
    for title, caption, path in report.figures:
        md += [f"## {_md(title)}", "", _md(caption), "", f"![{_md(title)}]({path.name})", ""]
        data = base64.b64encode(path.read_bytes()).decode()
        html.append(f"<h2>{e(title)}</h2><p>{e(caption)}</p><img style='max-width:100%' src='data:image/png;base64,{data}'>")
    if report.notes:
        md += ["## Notes", ""] + [f"- {_md(n)}" for n in report.notes]
        html.append("<h2>Notes</h2><ul>" + "".join(f"<li>{e(n)}</li>" for n in report.notes) + "</ul>")
    html.append("</body></html>")
    md_path, html_path = report.out / "report.md", report.out / "report.html"
    md_path.write_text("\n".join(md))
    html_path.write_text("".join(html))
    return md_path, html_path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m platform.report", description=__doc__.splitlines()[0])
    parser.add_argument("experiment", help="experiment id")
    parser.add_argument("--out", type=Path, required=True, help="directory for the figures and pages")
    parser.add_argument("--storage", help="storage root (default $RACING_STORAGE or ./runs)")
    parser.add_argument("--rollout", action="append", dest="rollouts", metavar="[RUN/]ROLLOUT",
                        help="rollouts for the signals figure (default: each controller's fastest lap)")
    parser.add_argument("--value-gate", type=int, default=0, help="gate (0-based) of the value sweep (default 0)")
    parser.add_argument("--stride", type=int, default=5, help="plot every k-th telemetry sample (default 5)")
    args = parser.parse_args(argv)
    console = cli.console()
    return cli.run(lambda: _main(args, console), console)


def _main(args: argparse.Namespace, console: Console) -> int:
    check_id(args.experiment, "EXPERIMENT_ID")
    root = indexed_root(args.storage)
    con = connect(root)
    found = run_query(con, f"SELECT count(*) AS n FROM rollouts WHERE experiment_id = {_q(args.experiment)}")
    if found.column("n")[0].as_py() == 0:
        raise BadInputError(f"no rollouts of experiment {args.experiment!r} in the index", where="EXPERIMENT_ID")
    started = time.perf_counter()
    args.out.mkdir(parents=True, exist_ok=True)
    report = Report(args.out)
    store = open_storage(args.storage)
    first = run_query(con, "SELECT run_id, path, track FROM rollouts WHERE experiment_id = "
                           f"{_q(args.experiment)} LIMIT 1").to_pylist()[0]
    track_log = log_file(store, args.experiment, first["run_id"], first["path"])
    try:
        track = read_track(track_log, first["track"]) if track_log.is_file() else None
    except Exception as exc:  # noqa: BLE001 - a damaged log: the figures go without gates
        report.notes.append(f"the track could not be read from {track_log} ({type(exc).__name__}): no gates drawn.")
        track = None
    store.pull(f"checkpoints/{args.experiment}")  # the trained policies of the value sweep (object stores)
    comparison_table(report, con, args.experiment)
    pilot_table(report, con, args.experiment)
    trajectories(report, con, args.experiment, track, max(1, args.stride))
    signals(report, con, args.experiment, args.rollouts)
    value_figure(report, root, args.experiment, args.value_gate)
    md, html = write_pages(report, args.experiment)
    console.print(f"wrote {len(report.figures)} figures, {md} and {html} in {time.perf_counter() - started:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
