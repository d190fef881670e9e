"""`orbital_manipulation campaign --bags DIR|BAG... --grid key=v1,v2 [--grid ...] --out DIR`: what-if sweeps.

Every bag (a bag folder, or every bag folder under DIR) is replayed (``tools.replay``) under every
point of the grid (the product of the ``--grid`` lists, ``--config`` under them) on the Dask
cluster of the campaigns (``tools.distributed``: ``--workers N`` or ``--scheduler ADDRESS``).
A grid key is a dotted parameter (``controller.constraints.orbital.safe_squared_distance``),
``haptic_bridge.<key>`` (the bridge and its force feedback), or ``mode`` (orbital|fixed: the mode
of the whole replay). Writes ``DIR/sweep.csv`` (a row per bag and grid point with the comparison
figures of ``tools.replay_compare.figures``, plus one ``recorded`` row per bag), ``DIR/summary.md``
and ``summary.json`` (per point: the median across bags) and ``DIR/plots/<figure>.png`` (each
headline figure against the first swept key). Rows are sorted (bag, point): the same on 1 or N
workers, apart from the wall-clock columns (``NONDETERMINISTIC``).
Exit status: 0 no replay crossed a constraint, 1 one did (or failed to run), 2 bad arguments.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from orbital_manipulation.tools import distributed

TABLE = "sweep.csv"
BASE = ["bag", "point", "kind", "steps", "held_steps", "violations", "error"]
NONDETERMINISTIC = ("wall_s", "step_time_us.median", "step_time_us.p99")
HEADLINE = ("tracking_error_mm.median", "tracking_error_mm.max", "held_fraction", "eye_angle_max_deg",
            "eye_tilt_max_deg", "D_OM_deviation_mm2.min", "D_OM_deviation_mm2.max", "fundus_area_mm2",
            "force_max_N", "force_felt_fraction", "worst_distance_margin_m", "near_boundary_s.total")
MODE_KEYS = ("mode", "controller.mode")


class GridError(ValueError):
    """A bad --grid key or value: exit 2, naming it."""


def add_arguments(p) -> None:
    g = p.add_argument_group("what-if sweep on recorded bags (instead of --sessions)")
    g.add_argument("--bags", nargs="+", metavar="DIR|BAG", help="bags to replay (a folder: every bag under it)")
    g.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2",
                   help="a parameter and its values (repeat: the product); e.g. "
                        "controller.constraints.orbital.safe_squared_distance=1e-7,2.5e-7 or mode=orbital,fixed")


# ---------------------------------------------------------------- the grid
def _schema() -> dict:
    from orbital_manipulation.core.parameters import NODE_SCHEMAS, SHARED
    from orbital_manipulation.core.spec import Str

    return {**SHARED, "mode": Str(choices=("orbital", "fixed")), "haptic_bridge": NODE_SCHEMAS["haptic_bridge"]}


def parse_grid(items: list) -> list:
    """[(key, [values])] from ``key=v1,v2`` texts, each value checked by the key's spec (GridError)."""
    import yaml

    from orbital_manipulation.core.spec import ConfigError, suggestion

    schema, out = _schema(), []
    for item in items:
        key, sep, values = item.partition("=")
        key = key.strip()
        if not sep or not key or not values.strip():
            raise GridError(f"--grid {item!r}: expected KEY=V1,V2,...")
        spec = schema
        for part in key.split("."):
            spec = spec.get(part) if isinstance(spec, dict) else None
        if spec is None or isinstance(spec, dict):
            raise GridError(f"--grid: unknown parameter '{key}'" + suggestion(key, schema))
        if any(k == key for k, _ in out):
            raise GridError(f"--grid: '{key}' given twice")
        vals = []
        for text in values.split(","):
            try:
                vals.append(spec.check(key, _value(text.strip())))
            except (ConfigError, yaml.YAMLError) as exc:
                raise GridError(f"--grid: bad value {text.strip()!r} of '{key}': {exc}") from None
        out.append((key, vals))
    return out


def _value(text: str):
    """A grid value: a number (1e-7 too, which YAML 1.1 reads as a string), else YAML (true, [1, 2])."""
    import yaml

    try:
        return int(text)
    except ValueError:
        try:
            return float(text)
        except ValueError:
            return yaml.safe_load(text)


def points(grid: list) -> list:
    """Every grid point as ((key, value), ...), in product order."""
    keys = [k for k, _ in grid]
    return [tuple(zip(keys, combo)) for combo in itertools.product(*(v for _, v in grid))]


def overrides(point) -> tuple[dict, str | None]:
    """(a parameter-file dict, the replay's mode) of a grid point."""
    data, mode = {}, None
    for key, value in point:
        if key in MODE_KEYS:
            mode = value
            continue
        section, parts = ("/**/haptic_bridge", key.split(".")[1:]) if key.startswith("haptic_bridge.") \
            else ("/**", key.split("."))
        node = data.setdefault(section, {"ros__parameters": {}})["ros__parameters"]
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return data, mode


def point_label(point) -> str:
    return " ".join(f"{k}={v}" for k, v in point) if point else "recorded"


def find_bags(items: list) -> list:
    """Bag folders (metadata.yaml) of each argument, sorted under a folder; ValueError for a path without any."""
    out = []
    for item in items:
        p = Path(item)
        found = [p] if (p / "metadata.yaml").is_file() else sorted(m.parent for m in p.rglob("metadata.yaml"))
        found = [f for f in found if f.name != "replay" or not (f.parent / "comparison.md").is_file()]
        if not found:
            raise ValueError(f"--bags {item}: no bag there (a folder with metadata.yaml, or folders of them)")
        out += [str(f.resolve()) for f in found]
    return sorted(dict.fromkeys(out))


# ---------------------------------------------------------------- one replay (on a worker)
def run_one(task) -> dict:
    """Worker side: ``(bag, point, config_text)`` -> a row: the replay's figures (point None: the recording's)."""
    from orbital_manipulation.tools import replay as R

    R.load_proxsuite()       # before the controller is imported: bit-reproducible rows
    from orbital_manipulation.tools import replay_compare as RC

    bag, point, text = task
    row = {"bag": bag, "point": point_label(point), "kind": "recorded" if point is None else "replayed", "error": ""}
    row.update({k: v for k, v in (point or ())})
    t0 = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix="om_sweep_"))
    try:
        if point is None:
            row.update(RC.figures(bag))
        else:
            config = None
            if text is not None:
                config = tmp / "config.yaml"
                config.write_text(text)
            data, mode = overrides(point)
            res = R.replay(bag, tmp / "out", config=config, overrides=data, mode=mode)
            row.update(RC.figures(res.bag))
            row.update(RC.replay_figures(res))
            row.update(steps=len(res.run.status), held_steps=res.run.held_steps,
                       violations=len(res.safety.violations))
    except Exception as exc:    # a point the bag cannot start from (StartupError ...) is a finding
        row["error"] = f"{type(exc).__name__}: {exc}".splitlines()[0]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    from orbital_manipulation.core.units import si_unit

    margins = [v for k, v in row.items() if k.startswith("worst_margin.") and ".D_OM" not in k
               and si_unit(k.split(".", 1)[1]) == "m"]
    if margins:
        row["worst_distance_margin_m"] = min(margins)
    near = [v for k, v in row.items() if k.startswith("near_boundary_s.") and ".D_OM" not in k]
    if near:
        row["near_boundary_s.total"] = float(sum(near))
    row["wall_s"] = time.perf_counter() - t0
    return row


# ---------------------------------------------------------------- the table, summary and plots
def columns(rows, keys) -> list:
    figs = sorted({k for r in rows for k in r} - set(BASE) - set(keys) - set(NONDETERMINISTIC))
    return BASE + list(keys) + figs + list(NONDETERMINISTIC)


def write_table(path, rows, cols) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({c: repr(r[c]) if isinstance(r.get(c), float) else r.get(c, "") for c in cols})


def summarize(rows, grid) -> list:
    """Per point (the recorded baseline first): the median of each numeric figure across bags."""
    order = ["recorded"] + [point_label(p) for p in points(grid)]
    out = []
    for label in order:
        sel = [r for r in rows if r["point"] == label and not r["error"]]
        med = {"point": label, "bags": len(sel)}
        for k in sorted({k for r in sel for k in r}):
            vals = [r[k] for r in sel if isinstance(r.get(k), (int, float)) and not isinstance(r.get(k), bool)]
            if vals and k not in BASE:
                med[k] = float(np.median(vals))
        out.append(med)
    return out


def summary_markdown(table, grid, info) -> str:
    keys = [k for k in HEADLINE if any(k in t for t in table)]
    L = [f"# Sweep: {info['bags']} bags x {info['points']} grid points ({info['cluster']}, {info['wall_s']:.1f} s)",
         "", "Grid: " + "; ".join(f"{k} = {', '.join(map(str, v))}" for k, v in grid), "",
         "Median across bags (units as named: mm, mm^2, deg, s, N; margins in m).", "",
         "| point | bags | " + " | ".join(keys) + " |", "|---|---|" + "---|" * len(keys)]
    for t in table:
        L.append(f"| {t['point']} | {t['bags']} | " + " | ".join(f"{t[k]:.5g}" if k in t else "-" for k in keys)
                 + " |")
    return "\n".join(L + ["", f"Rows: {TABLE}; plots: plots/<figure>.png", ""])


def plot(rows, grid, out: Path) -> list:
    """One PNG per headline figure against the first swept key (a line per value of the others)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    key, xs = grid[0]
    others = [k for k, _ in grid[1:]]
    (out / "plots").mkdir(exist_ok=True)
    written = []
    for fig_name in HEADLINE:
        fig, ax = plt.subplots(figsize=(6, 4))
        drew = False
        for combo in itertools.product(*(v for _, v in grid[1:])):
            sub = [r for r in rows if r["kind"] == "replayed" and all(r.get(k) == v for k, v in zip(others, combo))]
            ys = [np.median([r[fig_name] for r in sub if r.get(key) == x and fig_name in r] or [math.nan]) for x in xs]
            if np.isfinite(ys).any():
                ax.plot(range(len(xs)), ys, "o-", label=" ".join(f"{k}={v}" for k, v in zip(others, combo)) or None)
                drew = True
        rec = [r[fig_name] for r in rows if r["kind"] == "recorded" and fig_name in r]
        if rec:
            ax.axhline(float(np.median(rec)), color="gray", ls=":", label="recorded (median)")
        if drew:
            ax.set_xticks(range(len(xs)), [f"{x:g}" if isinstance(x, float) else str(x) for x in xs])
            ax.set(xlabel=key, ylabel=fig_name, title=f"{fig_name} (median across bags)")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
            fig.tight_layout()
            fig.savefig(out / "plots" / f"{fig_name}.png", dpi=80)
            written.append(fig_name)
        plt.close(fig)
    return written


# ---------------------------------------------------------------- main
def main(args) -> int:
    try:
        grid = parse_grid(args.grid)
        if not grid:
            raise GridError("--bags needs at least one --grid KEY=V1,V2,...")
        bags = find_bags(args.bags or [])
        distributed.check_arguments(args)
        text = distributed.config_text(args.config)
    except (ValueError, OSError) as exc:        # GridError, ConfigError are ValueErrors
        print(f"campaign: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    if any(out.resolve() == Path(b) or Path(b) in out.resolve().parents for b in bags):
        print(f"campaign: --out {out} is inside an input bag: a sweep never writes into one", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    tasks = [(b, None, text) for b in bags] + [(b, p, text) for b in bags for p in points(grid)]
    print(f"sweep {out}: {len(bags)} bags x {len(points(grid))} grid points = {len(tasks) - len(bags)} replays "
          f"(+ {len(bags)} recorded baselines)", flush=True)
    rows, t0 = [], time.perf_counter()
    try:
        with distributed.cluster(args) as client:
            cluster = distributed.describe(client)
            t0 = time.perf_counter()
            for i, (_, row) in enumerate(distributed.run_unordered(client, run_one, tasks), 1):
                rows.append(row)
                print(f"[{i}/{len(tasks)}] {Path(row['bag']).name} {row['point']}"
                      + (f": {row['error']}" if row["error"] else ""), flush=True)
    except ConnectionError as exc:
        print(f"campaign: {exc}", file=sys.stderr)
        return 2
    wall = time.perf_counter() - t0
    order = {label: i for i, label in enumerate(["recorded"] + [point_label(p) for p in points(grid)])}
    rows.sort(key=lambda r: (r["bag"], order[r["point"]]))
    write_table(out / TABLE, rows, columns(rows, [k for k, _ in grid]))
    table = summarize(rows, grid)
    info = {"bags": len(bags), "points": len(points(grid)), "cluster": cluster, "wall_s": wall}
    (out / "summary.md").write_text(summary_markdown(table, grid, info))
    (out / "summary.json").write_text(json.dumps({"info": info, "per_point": table}, indent=2))
    plotted = plot(rows, grid, out)
    bad = [r for r in rows if r["error"] or r.get("violations")]
    print(f"{len(rows)} rows in {wall:.1f} s on {cluster}; wrote {out / TABLE}, summary.md, {len(plotted)} plots"
          + (f"; {len(bad)} replays crossed a constraint or failed" if bad else ""), flush=True)
    return 1 if bad else 0
