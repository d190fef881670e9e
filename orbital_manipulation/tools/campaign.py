"""`orbital_manipulation campaign`: thousands of randomized operator sessions on Dask, and a report.

    orbital_manipulation campaign --sessions 1000 --out campaigns/c1 [--modes orbital,fixed]
        [--seed 0] [--duration 2] [--config FILE] [--workers N | --scheduler tcp://HOST:8786]
    orbital_manipulation campaign --bags DIR|BAG... --grid KEY=V1,V2 [--grid ...] --out DIR   (tools/sweep.py)

Session i of the campaign has seed ``S + i`` (``--seed S``) and mode ``modes[seed % len(modes)]``;
each one is the seeded randomized operator session of ``devices.sessions`` (speeds, jumps,
clutching, silent or NaN device input, pushes beyond the eye wall, mode switches) run in closed
loop on the core and judged by the independent ``core.safety_check``. Sessions run on a Dask
cluster (``tools.distributed``: a local one by default, one worker process per core, on
127.0.0.1 without a dashboard), stream back as they finish and are appended at once to
``DIR/sessions.csv`` (one row per session: seed, mode, duration, steps, held steps, violations,
the worst margin of every constraint in SI units: m, rad for C_i and C_j, rad/s for velocity).
Run the same command again after an interruption: the seeds already in the table are skipped
(``DIR/campaign.json`` records the duration and the parameter file; a different one is refused).
At the end the report is written from the whole table: ``DIR/summary.json``, ``DIR/report.md`` and
``DIR/margins.png`` (docs/reference/campaign.md). Exit status: 0 no violation, 1 violations (or
sessions that failed to run), 2 bad arguments.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import math
import os
import shlex
import signal
import sys
import time
from pathlib import Path

from orbital_manipulation.core.units import format_margin
from orbital_manipulation.tools import distributed, sweep
from orbital_manipulation.tools.arguments import non_negative_int, positive_float, positive_int

TABLE = "sessions.csv"
META = "campaign.json"
CONFIG_COPY = "config.yaml"
BASE_COLUMNS = ["seed", "mode", "duration_s", "switch_at_s", "light_guide_task", "segments", "steps",
                "held_steps", "violations", "violated", "error", "proxsuite", "wall_s"]
#: columns that are not a pure function of (seed, mode, duration, parameter file)
NONDETERMINISTIC = ("wall_s",)
WORST = "worst."
PROGRESS_EVERY_S = 2.0
REPRODUCIBLE_BUILD = "portable"     # ProxSuite build of every session (core/qp_solver.py)


# ---------------------------------------------------------------- arguments
def _modes(text):
    modes = [m.strip() for m in text.split(",") if m.strip()]
    bad = [m for m in modes if m not in ("orbital", "fixed")]
    if not modes or bad or len(set(modes)) != len(modes):
        raise argparse.ArgumentTypeError(f"expected a comma-separated list of orbital and/or fixed, got {text!r}")
    return modes


def add_arguments(p):
    p.add_argument("--sessions", type=positive_int, default=None, help="number of sessions (>= 1)")
    p.add_argument("--out", required=True, help="campaign folder (table, report, histograms); rerun to resume")
    p.add_argument("--modes", type=_modes, default=["orbital", "fixed"],
                   help="starting modes, comma-separated (default orbital,fixed; seed s runs modes[s %% len])")
    p.add_argument("--seed", type=non_negative_int, default=0,
                   help="first seed (default 0): sessions are seeds S..S+N-1")
    p.add_argument("--duration", type=positive_float, default=2.0, help="simulated seconds per session (default 2)")
    p.add_argument("--config", help="complete parameter file (default: the embedded config/default.yaml)")
    distributed.add_arguments(p)
    p.add_argument("--scaling", action="store_true",
                   help="measure instead: run the sessions on 1 worker, then on --workers (default: one per core), "
                        "into DIR/scaling_w1 and DIR/scaling_wN; print sessions/s, the ratio, and whether every row "
                        "is identical")
    sweep.add_arguments(p)


# ---------------------------------------------------------------- one session (on a worker)
def run_one(task) -> dict:
    """Worker side: judge the session ``(seed, mode, duration, config_text)``; a row dict."""
    from orbital_manipulation.core.qp_solver import import_proxsuite, loaded_build

    seed, mode, duration, text = task
    import_proxsuite(REPRODUCIBLE_BUILD)    # before the controller is imported: bit-reproducible solves
    from orbital_manipulation.devices import sessions

    t0 = time.perf_counter()
    cell, params = distributed.load_cell_from_text(text)
    session = sessions.random_session(seed, mode, duration)
    try:
        row = sessions.judge(session, cell, params)
        row["error"] = ""
    except Exception as exc:        # a session that cannot run (e.g. StartupError) is a finding, not a crash
        row = {"seed": seed, "mode": mode, "duration_s": duration, "switch_at_s": session.switch_at,
               "light_guide_task": session.light_guide_task, "segments": len(session.segments),
               "steps": 0, "held_steps": 0, "violations": 0, "violated": "", "worst": {},
               "error": f"{type(exc).__name__}: {exc}"}
    row["wall_s"] = time.perf_counter() - t0
    row["proxsuite"] = loaded_build()
    return row


def warm_up(text) -> str:
    """Worker side, once: ProxSuite's reproducible build, the controller and the cell loaded."""
    from orbital_manipulation.core.qp_solver import import_proxsuite, loaded_build

    import_proxsuite(REPRODUCIBLE_BUILD)
    import orbital_manipulation.devices.sessions  # noqa: F401
    distributed.load_cell_from_text(text)
    return loaded_build()


# ---------------------------------------------------------------- the table
def columns_for(cell, params) -> list:
    from orbital_manipulation.devices.sessions import constraint_names

    return BASE_COLUMNS + [WORST + n for n in constraint_names(cell, params)]


def flatten(row: dict, columns: list) -> dict:
    out = {c: row.get(c, "") for c in BASE_COLUMNS}
    for name, v in row.get("worst", {}).items():
        if WORST + name in columns:
            out[WORST + name] = repr(float(v))
    for c in ("switch_at_s",):
        out[c] = "" if out[c] is None else repr(float(out[c]))
    for c in ("duration_s", "wall_s"):
        out[c] = repr(float(out[c]))
    return out


def read_table(path: Path):
    """(header, rows as dicts) of a campaign table; a torn last line (interrupted write) is dropped
    and the file rewritten without it."""
    if not path.is_file():
        return None, []
    text = path.read_text()
    lines = text.splitlines(keepends=True)
    if not lines:
        return None, []
    torn = not lines[-1].endswith("\n")
    header = next(csv.reader([lines[0]]))
    rows, good = [], [lines[0]]
    for line in lines[1:]:
        if torn and line is lines[-1]:
            break
        fields = next(csv.reader([line]))
        if len(fields) != len(header):
            continue
        rows.append(dict(zip(header, fields)))
        good.append(line)
    if len(good) != len(lines):
        path.write_text("".join(good))
    return header, rows


def parse_row(r: dict) -> dict:
    """A table row with numbers as numbers (worst margins float, nan when empty)."""
    out = dict(r)
    for k in ("seed", "segments", "steps", "held_steps", "violations"):
        out[k] = int(r[k])
    for k in ("duration_s", "wall_s"):
        out[k] = float(r[k])
    out["switch_at_s"] = float(r["switch_at_s"]) if r["switch_at_s"] else None
    out["worst"] = {k[len(WORST):]: float(v) for k, v in r.items() if k.startswith(WORST) and v != ""}
    return out


def load_rows(out_dir) -> list:
    """The campaign table of ``out_dir`` as parsed rows."""
    _, rows = read_table(Path(out_dir) / TABLE)
    return [parse_row(r) for r in rows]


# ---------------------------------------------------------------- main
def main(args) -> int:
    from orbital_manipulation.core.cell import load_cell

    if args.bags or args.grid:      # a what-if sweep on recorded bags (tools/sweep.py)
        return sweep.main(args)
    if args.sessions is None:
        print("campaign: --sessions N is required (or --bags ... --grid KEY=V1,V2 for a sweep)", file=sys.stderr)
        return 2

    try:
        distributed.check_arguments(args)
        text = distributed.config_text(args.config)
        cell, params = load_cell(args.config)
    except (ValueError, OSError) as exc:       # ConfigError is a ValueError
        print(f"campaign: {exc}", file=sys.stderr)
        return 2
    if args.scaling:
        return scaling(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"duration_s": args.duration, "config": str(Path(args.config).resolve()) if args.config else None,
            "config_sha256": hashlib.sha256((text or "").encode()).hexdigest() if text else None}
    meta_path = out / META
    if meta_path.is_file():
        old = json.loads(meta_path.read_text())
        for key in ("duration_s", "config_sha256"):
            if old.get(key) != meta[key]:
                print(f"campaign: {out} holds a campaign with {key} = {old.get(key)!r}, this one has "
                      f"{meta[key]!r}; use another --out (rows of different campaigns are never mixed)",
                      file=sys.stderr)
                return 2
    else:
        meta_path.write_text(json.dumps(meta, indent=2) + "\n")
    if text is not None:
        (out / CONFIG_COPY).write_text(text)
    columns = columns_for(cell, params)
    table = out / TABLE
    header, rows = read_table(table)
    if header is not None and header != columns:
        print(f"campaign: {table} has other columns than this version writes; use another --out", file=sys.stderr)
        return 2
    done = {(int(r["seed"]), r["mode"]) for r in rows}
    seeds = range(args.seed, args.seed + args.sessions)
    todo = [(s, args.modes[s % len(args.modes)]) for s in seeds]
    todo = [t for t in todo if t not in done]
    skipped = args.sessions - len(todo)
    print(f"campaign {out}: {args.sessions} sessions of {args.duration:g} s "
          f"(seeds {args.seed}..{args.seed + args.sessions - 1}, modes {','.join(args.modes)})"
          + (f", {skipped} already in {TABLE}: resuming" if skipped else ""), flush=True)
    run = {"interrupted": False}
    if todo:
        try:
            run = _run(args, out, table, columns, header is None, todo, text)
        except ConnectionError as exc:
            print(f"campaign: {exc}", file=sys.stderr)
            return 2
    summary = write_report(out, load_rows(out), config=str(out.resolve() / CONFIG_COPY) if text is not None else None,
                           run=run)
    print(f"{summary['sessions']} sessions, {summary['simulated_hours']:.3f} h simulated, "
          f"{summary['violating_sessions']} with a violation, {len(summary['errors'])} failed to run; "
          f"wrote {out}/summary.json, report.md, margins.png", flush=True)
    if run.get("interrupted"):
        print("interrupted: run the same command again to resume", flush=True)
        return 130
    return 0 if summary["violating_sessions"] == 0 and not summary["errors"] else 1


def _run(args, out, table, columns, new_table, todo, text) -> dict:
    tasks = [(s, m, args.duration, text) for s, m in todo]
    # SIGINT (Ctrl-C, or `kill -INT` from a supervisor) interrupts the campaign and keeps its rows,
    # also when it was started in the background by a non-interactive shell, which leaves SIGINT
    # ignored (as the launcher does)
    try:
        old_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    except ValueError:                  # not the main thread: leave the handler alone
        old_int = None
    try:
        return _run_tasks(args, out, table, columns, new_table, tasks, text)
    finally:
        if old_int is not None:
            signal.signal(signal.SIGINT, old_int)


def _run_tasks(args, out, table, columns, new_table, tasks, text) -> dict:
    from orbital_manipulation.devices.sessions import margin_unit

    t_start = time.perf_counter()
    load0 = os.getloadavg()
    info = {"interrupted": False, "sessions_run": 0, "load_start": load0}
    with open(table, "a", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        if new_table:
            writer.writeheader()
            fh.flush()
        try:
            with distributed.cluster(args) as client:
                info["cluster"] = distributed.describe(client)
                t1 = time.perf_counter()
                client.run(warm_up, text)       # imports and the cell on every worker, outside the rate
                t0 = time.perf_counter()
                info["cluster_start_s"], info["warm_up_s"] = t1 - t_start, t0 - t1
                print(f"Dask: {info['cluster']} ({info['cluster_start_s']:.1f} s to start, "
                      f"{info['warm_up_s']:.1f} s to load the cell on the workers)", flush=True)
                last, done, violations = t0, 0, 0
                worst = (math.inf, None, None)
                for _, row in distributed.run_unordered(client, run_one, tasks):
                    writer.writerow(flatten(row, columns))
                    fh.flush()
                    done += 1
                    violations += row["violations"] > 0
                    for name, v in row["worst"].items():
                        if margin_unit(name) == "m" and v < worst[0]:
                            worst = (v, name, row["seed"])
                    now = time.perf_counter()
                    if now - last >= PROGRESS_EVERY_S or done == len(tasks):
                        last = now
                        rate = done / (now - t0)
                        eta = (len(tasks) - done) / rate if rate > 0 else math.inf
                        w = f"{worst[1]} {format_margin(worst[1], worst[0])} (seed {worst[2]})" if worst[1] else "-"
                        print(f"[{done:6d}/{len(tasks)}] {rate:6.2f} sessions/s, ETA {eta:5.0f} s, "
                              f"violations {violations}, worst distance margin so far {w}", flush=True)
                info["sessions_run"] = done
                info["wall_s"] = time.perf_counter() - t0
                info["sessions_per_s"] = done / info["wall_s"] if info["wall_s"] > 0 else None
        except KeyboardInterrupt:
            info["interrupted"] = True
    info["load_end"] = os.getloadavg()
    return info


# ---------------------------------------------------------------- report
def replay_command(row: dict, out_dir, config: str | None) -> str:
    bag = Path(out_dir).resolve() / "replay" / f"seed_{row['seed']}_{row['mode']}"
    cmd = ["orbital_manipulation", "simulate", "--seed", str(row["seed"]), "--mode", row["mode"],
           "--duration", repr(float(row["duration_s"]))]
    if config:
        cmd += ["--config", str(config)]
    return shlex.join(cmd + ["--bag", str(bag)])


def summarize(rows: list, out_dir=".", config: str | None = None) -> dict:
    from orbital_manipulation.devices.sessions import margin_unit

    worst = {}
    for r in rows:
        for name, v in r["worst"].items():
            if name not in worst or v < worst[name]["margin"]:
                worst[name] = {"margin": v, "unit": margin_unit(name), "seed": r["seed"], "mode": r["mode"]}
    bad = [r for r in rows if r["violations"] > 0]
    return {
        "sessions": len(rows),
        "sessions_per_mode": {m: sum(r["mode"] == m for r in rows) for m in sorted({r["mode"] for r in rows})},
        "simulated_hours": sum(r["duration_s"] for r in rows if not r["error"]) / 3600.0,
        "steps": sum(r["steps"] for r in rows), "held_steps": sum(r["held_steps"] for r in rows),
        "violating_sessions": len(bad),
        "violations": [{"seed": r["seed"], "mode": r["mode"], "constraints": r["violated"].split(";"),
                        "replay": replay_command(r, out_dir, config)} for r in sorted(bad, key=lambda r: r["seed"])],
        "errors": [{"seed": r["seed"], "mode": r["mode"], "error": r["error"]} for r in rows if r["error"]],
        "worst": dict(sorted(worst.items(), key=lambda kv: kv[0])),
        "session_wall_s": {"total": sum(r["wall_s"] for r in rows),
                           "mean": (sum(r["wall_s"] for r in rows) / len(rows)) if rows else None},
    }


def _scale(unit):
    return {"m": (1e3, "mm"), "rad": (1e3, "mrad"), "rad/s": (1e3, "mrad/s")}[unit]


def write_report(out_dir, rows, config=None, run=None) -> dict:
    out_dir = Path(out_dir)
    s = summarize(rows, out_dir, config)
    if run:
        s["last_run"] = run
    (out_dir / "summary.json").write_text(json.dumps(s, indent=2, default=str) + "\n")
    lines = [f"# Campaign {out_dir.name}", "",
             f"- sessions: {s['sessions']} ({', '.join(f'{m} {n}' for m, n in s['sessions_per_mode'].items())}), "
             f"{s['simulated_hours']:.4f} h simulated, {s['steps']} control steps, {s['held_steps']} held",
             f"- sessions with a violation (independent check): **{s['violating_sessions']}**",
             f"- sessions that failed to run: {len(s['errors'])}"]
    if run and run.get("sessions_per_s"):
        lines.append(f"- last run: {run['sessions_run']} sessions in {run['wall_s']:.1f} s = "
                     f"{run['sessions_per_s']:.2f} sessions/s on {run.get('cluster')}, load average "
                     f"{run['load_start'][0]:.2f} -> {run['load_end'][0]:.2f}")
    lines += ["", "## Worst margin per constraint", "", "| constraint | worst margin | seed | mode |",
              "|---|---|---|---|"]
    for name, w in s["worst"].items():
        lines.append(f"| {name} | {format_margin(name, w['margin'])} | {w['seed']} | {w['mode']} |")
    if s["violations"]:
        lines += ["", "## Violations: replay each session (writes its bag; then "
                      "`orbital_manipulation report BAG --out DIR`)", ""]
        for v in s["violations"]:
            lines += [f"- seed {v['seed']} ({v['mode']}): {', '.join(v['constraints'])}", "",
                      f"      {v['replay']}", ""]
    if s["errors"]:
        lines += ["", "## Sessions that failed to run", ""] + [f"- seed {e['seed']} ({e['mode']}): {e['error']}"
                                                              for e in s["errors"]]
    (out_dir / "report.md").write_text("\n".join(lines) + "\n")
    if rows:
        plot_histograms(rows, out_dir / "margins.png")
    return s


def plot_histograms(rows, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from orbital_manipulation.core.safety_check import TOLERANCE
    from orbital_manipulation.devices.sessions import margin_unit

    names = sorted({n for r in rows for n in r["worst"]})
    ncol = 5
    nrow = max(1, math.ceil(len(names) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.2 * ncol, 2.5 * nrow), squeeze=False)
    for ax in axes.flat[len(names):]:
        ax.set_visible(False)
    for ax, name in zip(axes.flat, names):
        k, u = _scale(margin_unit(name))
        v = k * np.array([r["worst"][name] for r in rows if name in r["worst"]])
        lo, hi = float(v.min()), float(v.max())
        ax.hist(v, bins=30, range=(lo, hi) if hi > lo else None, color="tab:blue")
        if lo <= 0.0 or lo < 0.25 * (hi - lo):      # the boundary (0) near the data: draw it
            ax.axvline(0.0, color="red", lw=1)
        ax.text(0.02, 0.95, f"min {lo:.4g} {u}", transform=ax.transAxes, fontsize=6, va="top",
                color="red" if lo < -k * TOLERANCE else "black")     # a violation: below -1e-6 SI
        ax.set_title(name, fontsize=8)
        ax.set_xlabel(f"worst margin per session ({u})", fontsize=7)
        ax.set_ylabel("sessions", fontsize=7)
        ax.tick_params(labelsize=6)
    fig.suptitle(f"worst margin per session, {len(rows)} sessions (red line: the constraint's boundary, "
                 "margin < 0 violates)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    fig.savefig(path, dpi=90)
    plt.close(fig)


# ---------------------------------------------------------------- scaling
def scaling(args) -> int:
    """The same sessions on 1 worker and on N: sessions/s of each (cluster start excluded), the
    ratio, identical rows; ``DIR/scaling.json``."""
    import copy

    if args.scheduler:
        print("campaign: --scaling compares local clusters; it does not take --scheduler", file=sys.stderr)
        return 2
    n = args.workers or distributed.default_workers()
    out = Path(args.out)
    result = {"sessions": args.sessions, "duration_s": args.duration, "runs": {}}
    tables = {}
    for w in sorted({1, n}):
        sub = copy.copy(args)
        sub.scaling, sub.workers, sub.out = False, w, str(out / f"scaling_w{w}")
        if (out / f"scaling_w{w}" / TABLE).exists():
            print(f"campaign: {sub.out} exists; --scaling needs fresh folders", file=sys.stderr)
            return 2
        rc = main(sub)
        if rc not in (0, 1):
            return rc
        s = json.loads((Path(sub.out) / "summary.json").read_text())
        result["runs"][w] = {k: s["last_run"][k] for k in ("sessions_per_s", "wall_s", "load_start", "load_end",
                                                            "cluster")}
        tables[w] = {(r["seed"], r["mode"]): {k: v for k, v in r.items() if k not in NONDETERMINISTIC}
                     for r in read_table(Path(sub.out) / TABLE)[1]}
    rates = {w: r["sessions_per_s"] for w, r in result["runs"].items()}
    result["speedup"] = rates[n] / rates[1] if n != 1 else 1.0
    result["identical_rows"] = all(t == tables[1] for t in tables.values())
    (out / "scaling.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"scaling: 1 worker {rates[1]:.3f} sessions/s, {n} workers {rates[n]:.3f} sessions/s: "
          f"x{result['speedup']:.2f}; rows identical: {result['identical_rows']} (load average "
          f"{result['runs'][1]['load_start'][0]:.2f} at the start, {result['runs'][n]['load_end'][0]:.2f} at the end)")
    return 0 if result["identical_rows"] else 1
