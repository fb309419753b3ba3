"""Tables and figures of the FuD-RL paper's Section V from run folders.

Run:  python benchmark/report.py --runs runs --out benchmark/out --compare

Reads every run folder under --runs (as written by the sac_*.py scripts: `episodes.csv`, `summary.json`,
`traces/`), keeps one run per (exp_name, task, seed) (the latest), and writes `report.md` and the figures to
--out; the tables are printed too. Runs without `summary.json` (unfinished or crashed) are read from their
folder name and `episodes.csv` and listed under the tables. A folder that cannot be read as a run (summary.json
not valid JSON or not a run's, episodes.csv missing beside a summary, cut short or not numbers) is skipped with
a one-line warning naming it; the last line of the output counts them.

The exp names are the rows of benchmark/experiments.py, the kit's one registry: `EXPERIMENTS` is what launch.py
runs, and each experiment's `Table` the paper's table its rows fill, by the paper's names of the rows (a table may show
another experiment's row: a shared setting, run once). A finished run under its script's default exp name
(sac_baseline, sac_furl, sac_fudrl, or an ablation's file name: a script started without --exp-name) is scored in the
row of the same script and flag values under the same protocol (`experiments.kit_row`): `sac_fudrl.py --rho 0.05 --lam
80 --preload-positives F` is fudrl_rho0.05_lam80, `sac_furl.py --rho 0.05` from scratch furl_scratch_rho0.05 (with
--stop-after-successes furl_stage1_rho0.05); the report lists each such run. A run that is no row keeps its name.
Any other exp name goes to an "Other settings" table.

Metrics (Section V-C): RAS(e; w) = mean success over the last w episodes (clipped at the first), taken at the
episode that ends closest to the budget, in percent, mean over seeds; TTFS = 1-based index of the first
successful episode, mean ± std over the seeds that succeeded (std with ddof = 0). The budget is by default the
paper's, which varies by task (Sec. V-C names no numbers; `ras_budgets` in paper_tables.json holds the steps of the
authors' analysis code: drawer-open 150k, door-open 200k, window-open 100k, window-close 100k, push 497.5k,
button-press-topdown 200k); `--budget run` takes each run's --total-timesteps, `--budget N` any number of steps.
Tasks outside the paper's six get columns of their own, without paper numbers (their `--budget paper` is 500k
steps, the paper's training budget), after the paper's tasks; an average over them is not compared with the paper's.

Marks in the RAS tables: `(short: 100k of 200k)`, the cell's runs ended before the budget (at 100k steps, the budget
200k) and are scored at their last episode, also listed on the console; `(at 100k)`, the step the cell's runs are
scored at, where the cells of its column, the seeds of the cell or (--budget run) the runs of its row differ: such
a column has no bold entry, nor has Avg unless every row has the same tasks at the same steps. With --compare,
`vs P (D)` where ours is the paper's metric (scored at the paper's budget, and for Avg all six tasks); elsewhere
`(paper P)`, without a difference.
"""
import argparse
import csv
import itertools
import json
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

HERE = Path(__file__).resolve().parent
if str(HERE.parent) not in sys.path:
    sys.path.insert(0, str(HERE.parent))  # the repository root, for fudrl_utils
from benchmark.experiments import EXPERIMENTS, FIG3_ROWS, FIG4_ROWS, FIG4_TASKS, PAPER_TASKS, kit_row  # noqa: E402
from fudrl_utils import metrics  # noqa: E402  (NumPy only: the report needs no torch)

TASKS = list(PAPER_TASKS)
DEFAULT_BUDGET = 500_000  # the paper's training budget, used for runs without summary.json
PAPER_EPISODES = 1000  # "All runs use a horizon of 1,000 episodes" (Sec. V-C): Table I's "never" means in 1,000


PAPER_BUDGETS = metrics.PAPER_RAS_BUDGETS

# The report's tables, from the registry: table id -> (title, key in paper_tables.json, {exp_name: paper row}).
TABLES = {name: (e.table.title, e.table.paper_key, {row.exp_name: label for row, label in e.table.rows})
          for name, e in EXPERIMENTS.items() if e.table is not None}
FIG3_EXPS = [row.exp_name for row in FIG3_ROWS]
FIG4_EXPS = [row.exp_name for row in FIG4_ROWS]
# The scripts' default exp names (a script started without --exp-name): the stems of the kit's training scripts
SCRIPT_NAMES = sorted({Path(row.script).stem for e in EXPERIMENTS.values() for row in e.rows
                       if not row.script.startswith("tools/")})


def setting_name(exp_name: str, args: dict) -> str:
    """The kit's exp name of a run under its script's default exp name (its script's stem), from the script and its
    flags (`args`); any other exp name, and a run that is no row of the kit, unchanged."""
    row = kit_row(exp_name, args)
    return exp_name if row is None else row.exp_name


# Metrics (Section V-C): fudrl_utils/metrics.py, the runs' own
running_average_success, budget_episode = metrics.running_average_success, metrics.budget_episode
ras_at_budget, time_to_first_success = metrics.ras_at_budget, metrics.time_to_first_success


# Run folders
@dataclass
class RunRecord:
    """A run folder as the report reads it back: its setting, task, seed and episodes, and its summary."""

    path: Path
    exp_name: str
    task: str
    seed: int
    start_time: int  # the unix time of the folder name: the latest of duplicate runs wins
    end_steps: list  # global step at the end of each episode
    successes: list  # z_i of each episode
    summary: Optional[dict]  # None while the run is unfinished (or crashed)
    named_as: Optional[str] = None  # the script's default exp name the run had, where setting_name renamed it

    def budget(self, budget) -> int:
        """`budget`: a number of steps, "paper" (the task's RAS budget, Sec. V-C) or "run" (its --total-timesteps)."""
        if budget == "paper":
            return PAPER_BUDGETS.get(self.task, DEFAULT_BUDGET)
        if budget not in (None, "run"):
            return int(budget)
        return self.summary["args"].get("total_timesteps", DEFAULT_BUDGET) if self.summary else DEFAULT_BUDGET

    def ras(self, budget: Optional[int], w: int) -> Optional[float]:
        s, budget = self.summary, self.budget(budget)
        if s and "ras_at_budget" in s and s.get("ras_window") == w and s["args"].get("total_timesteps") == budget:
            return s["ras_at_budget"]
        return ras_at_budget(self.end_steps, self.successes, budget, w)

    def scored_step(self, budget) -> Optional[int]:
        """The end step of the episode the RAS is taken at."""
        return self.end_steps[budget_episode(self.end_steps, self.budget(budget))] if self.end_steps else None

    def is_short(self, budget) -> bool:
        """The run ended before the budget, so it is scored at its last episode."""
        return bool(self.end_steps) and self.end_steps[-1] < self.budget(budget)

    def ttfs(self) -> Optional[int]:
        if self.summary and "ttfs" in self.summary:
            return self.summary["ttfs"]
        return time_to_first_success(self.successes)

    def ttfs_step(self) -> Optional[int]:
        """The env step at which the TTFS episode ended (for the vertical lines of Figs. 3 and 4)."""
        t = self.ttfs()
        return self.end_steps[t - 1] if t is not None and t <= len(self.end_steps) else None


class NotARun(Exception):
    """A folder under --runs that cannot be read as a run: reported in one line and skipped."""


def read_episodes(path: Path, finished: bool) -> tuple:
    """(end steps, successes) of an episodes.csv. Of an unfinished run (no summary.json) a last row cut short is
    dropped: the run may have been stopped while writing it. Any other row that is not whole is an error."""
    if not path.is_file():
        raise NotARun(f"no {path.name}" + (" beside its summary.json" if finished else ""))
    try:
        with open(path, newline="") as f:
            rows = [row for row in csv.reader(f) if row]
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise NotARun(f"cannot read {path.name} ({type(e).__name__}: {str(e)[:100]})")
    if not rows or not {"global_step", "success"} <= set(rows[0]):
        raise NotARun(f"{path.name} has no global_step and success columns")
    header = rows[0]
    step_col, success_col = header.index("global_step"), header.index("success")
    end_steps, successes = [], []
    for n, row in enumerate(rows[1:], start=2):
        try:
            if len(row) != len(header):
                raise ValueError
            step, z = int(row[step_col]), float(row[success_col])
            if z not in (0.0, 1.0):
                raise ValueError
        except ValueError:
            if n == len(rows) and not finished:
                break
            raise NotARun(f"{path.name} row {n} is cut short or not numbers ({','.join(row)[:60]!r})") from None
        end_steps.append(step)
        successes.append(int(z))
    return end_steps, successes


def read_summary(path: Path) -> dict:
    """summary.json: a dict whose `args` name the task, exp name and seed, with numbers where numbers belong."""
    try:
        summary = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise NotARun(f"{path.name} is not valid JSON ({type(e).__name__}: {str(e)[:100]})")
    args = summary.get("args") if isinstance(summary, dict) else None
    if not isinstance(args, dict) or not isinstance(args.get("task"), str) or \
            not isinstance(args.get("exp_name"), str) or type(args.get("seed")) is not int:
        raise NotARun(f"{path.name} is not a run summary (no args with task, exp_name and seed)")
    kinds = {"total_timesteps": (int,), "episodes": (int,), "ras_window": (int,), "ras_at_budget": (int, float),
             "ttfs": (int,)}
    for key, kind in kinds.items():
        value = args.get(key) if key == "total_timesteps" else summary.get(key)
        if value is not None and type(value) not in kind:
            raise NotARun(f"{path.name}: {key} is {value!r}, not a number")
    return summary


def read_run(run_dir: Path) -> RunRecord:
    """A run folder `{task}__{exp_name}__{seed}__{unix time}`; summary.json, when present, names the run. Raises
    NotARun for a folder that is not a readable run."""
    parts = run_dir.name.split("__")
    summary_path = run_dir / "summary.json"
    summary = read_summary(summary_path) if summary_path.is_file() else None
    start_time = int(parts[-1]) if len(parts) >= 4 and parts[-1].isdigit() else int(run_dir.stat().st_mtime)
    if summary is not None:
        args = summary["args"]
        task, exp_name, seed = args["task"], args["exp_name"], args["seed"]
    elif len(parts) >= 4 and parts[-2].lstrip("-").isdigit():
        task, exp_name, seed = parts[0], "__".join(parts[1:-2]), int(parts[-2])
    else:
        raise NotARun("neither summary.json nor a run-folder name")
    task = task[: -len("-v3")] if task.endswith("-v3") else task
    end_steps, successes = read_episodes(run_dir / "episodes.csv", finished=summary is not None)
    if summary is not None and summary.get("episodes") not in (None, len(successes)):
        raise NotARun(f"episodes.csv holds {len(successes)} episodes, summary.json says {summary['episodes']}")
    setting = exp_name if summary is None else setting_name(exp_name, summary["args"])
    return RunRecord(run_dir, setting, task, seed, start_time, end_steps, successes, summary,
               exp_name if setting != exp_name else None)


def load_runs(root: Path) -> tuple:
    """({(exp_name, task, seed): RunRecord} for every run folder under root, the latest run of each key; the number of
    folders skipped as not readable runs, each with a one-line warning)."""
    folders = {p.parent for name in ("episodes.csv", "summary.json") for p in root.rglob(name)}
    runs, skipped = {}, 0
    for folder in sorted(folders):
        try:
            run = read_run(folder)
        except NotARun as e:
            print(f"warning: skipped {folder}: {e}", file=sys.stderr)
            skipped += 1
            continue
        key = (run.exp_name, run.task, run.seed)
        if key in runs:
            older, run = sorted([runs[key], run], key=lambda r: r.start_time)
            print(f"duplicate run {key}: using {run.path}, ignoring {older.path}", file=sys.stderr)
        runs[key] = run
    return runs, skipped


def by_setting(runs: dict) -> dict:
    """{exp_name: {task: [RunRecord, ...] sorted by seed}}."""
    out = {}
    for (exp_name, task, _), run in sorted(runs.items()):
        out.setdefault(exp_name, {}).setdefault(task, []).append(run)
    return out


# Tables
def paper_entry(paper: dict, key: str, row: str, col: str):
    """The paper's number for a row and column ("avg" for the average), or None where it has none."""
    p = paper[key]
    if row in p:
        p = p[row]
    if isinstance(p, dict):
        return p.get(col)
    return p if col == "avg" else None  # Table II gives only the average


def markdown(header: list, rows: list) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def steps_text(steps) -> str:
    """Env steps in thousands: 2k, 497.5k; a range as 2k-100k."""
    ks = [f"{step / 1000:g}k" for step in (min(steps), max(steps))]
    return ks[0] if ks[0] == ks[1] else "-".join(ks)


@dataclass
class Cell:
    """One setting on one task: the mean RAS over its seeds and where the runs were scored."""
    value: float  # mean RAS over the seeds, in %
    seeds: int
    steps: tuple  # the distinct steps its runs are scored at, sorted
    budgets: tuple  # the distinct budgets its runs are scored for, sorted
    short: int  # runs that ended before their budget (scored at their last episode)


def ras_cells(settings: dict, exp_name: str, budget, w: int) -> dict:
    """{task: Cell} of one setting, for the tasks where it has runs with episodes."""
    cells = {}
    for task, runs in settings.get(exp_name, {}).items():
        runs = [r for r in runs if r.successes]
        if runs:
            cells[task] = Cell(100 * float(np.mean([r.ras(budget, w) for r in runs])), len(runs),
                               tuple(sorted({r.scored_step(budget) for r in runs})),
                               tuple(sorted({r.budget(budget) for r in runs})), sum(r.is_short(budget) for r in runs))
    return cells


def ras_table(title: str, rows: dict, settings: dict, budget, w: int, paper=None) -> str:
    """Rows = settings, columns = the tasks + Avg; the best entry of each column in bold (**) where the column's
    cells are scored at one step; the marks of the module's docstring.

    paper: (the paper's tables, key) to print the paper's number in every cell the paper has.
    """
    cells = {e: ras_cells(settings, e, budget, w) for e in rows}
    cells = {e: c for e, c in cells.items() if c}
    if not cells:
        return ""
    present = {t for by_task in cells.values() for t in by_task}
    columns = [t for t in TASKS if t in present] + sorted(present - set(TASKS))
    steps = {t: {c[t].steps for c in cells.values() if t in c} for t in columns}
    one_step = {t: len(steps[t]) == 1 and len(next(iter(steps[t]))) == 1 for t in columns}
    signatures = {tuple((t, c.steps) for t, c in by_task.items()) for by_task in cells.values()}
    comparable_avg = len(signatures) == 1 and all(one_step[t] for t in columns)
    best = {t: max(round(c[t].value, 1) for c in cells.values() if t in c) for t in columns}
    averages = {e: float(np.mean([c.value for c in by_task.values()])) for e, by_task in cells.items()}
    best_avg = max(round(v, 1) for v in averages.values())
    table = []
    for exp_name, by_task in cells.items():
        label = rows[exp_name]
        row = [f"{label} (`{exp_name}`)" if label != exp_name else f"`{exp_name}`"]
        # --budget run: runs of different lengths in one row are scored at different steps
        mixed = budget == "run" and len({c.budgets for c in by_task.values()}) > 1
        for t in columns:
            c = by_task.get(t)
            if c is None:
                row.append("")
                continue
            text = f"{c.value:.1f}"
            if len(cells) > 1 and one_step[t] and round(c.value, 1) == best[t]:
                text = f"**{text}**"
            if c.short:
                seeds = f", {c.short}/{c.seeds} seeds" if c.short < c.seeds else ""
                text += f" (short: {steps_text(c.steps)} of {steps_text(c.budgets)}{seeds})"
            elif not one_step[t] or mixed:
                text += f" (at {steps_text(c.steps)})"
            p = None if paper is None else paper_entry(*paper, label, t)
            if p is not None:
                ours = not c.short and c.steps == (PAPER_BUDGETS.get(t),)  # the paper's metric
                text += f" vs {p:.1f} ({c.value - p:+.1f})" if ours else f" (paper {p:.1f})"
            row.append(text)
        v, n, outside = averages[exp_name], len(by_task), [t for t in by_task if t not in TASKS]
        text = f"**{v:.1f}**" if len(cells) > 1 and comparable_avg and round(v, 1) == best_avg else f"{v:.1f}"
        if outside:
            text += f" ({n} tasks, {len(outside)} not in the paper)"
        elif n < len(TASKS):
            text += f" ({n}/{len(TASKS)} tasks)"
        if any(c.short for c in by_task.values()):
            text += " (short runs)"
        elif mixed:
            text += " (runs of different lengths)"
        p = None if paper is None or outside else paper_entry(*paper, label, "avg")
        if p is not None:
            ours = n == len(TASKS) and all(not c.short and c.steps == (PAPER_BUDGETS[t],) for t, c in by_task.items())
            text += f" vs {p:.1f} ({v - p:+.1f})" if ours else f" (paper {p:.1f}, {len(TASKS)} tasks)"
        row.append(text)
        counts = [c.seeds for c in by_task.values()]
        row.append(str(min(counts)) if min(counts) == max(counts) else f"{min(counts)}-{max(counts)}")
        table.append(row)
    header = ["Setting"] + columns + ["Avg", "seeds"]
    return f"### {title}\n\n" + markdown(header, table)


def short_runs(runs: dict, budget) -> list:
    """The runs of the RAS tables (all but Table I's) that ended before their budget, as lines for the console."""
    ttfs_only = set(TABLES["table1"][2])
    return [f"{r.task} `{r.exp_name}` seed {r.seed}: {steps_text([r.end_steps[-1]])} of "
            f"{steps_text([r.budget(budget)])} steps ({r.path.name})"
            for _, r in sorted(runs.items()) if r.is_short(budget) and r.exp_name not in ttfs_only]


def ttfs_table(title: str, rows: dict, settings: dict, paper=None) -> str:
    """TTFS mean ± std over the seeds that succeeded; seeds that never did are counted apart."""
    found = {t for e in rows for t in settings.get(e, {})}
    columns = [t for t in TASKS if t in found] + sorted(found - set(TASKS))  # the paper's tasks first
    table = []
    for exp_name, label in rows.items():
        if exp_name not in settings:
            continue
        row = [f"{label} (`{exp_name}`)"]
        for task in columns:
            runs = settings[exp_name].get(task, [])
            values = [r.ttfs() for r in runs if r.ttfs() is not None]
            text = f"{np.mean(values):.0f} ± {np.std(values):.0f}" if values else "none"
            never = [r for r in runs if r.ttfs() is None]
            if never:
                short = sorted(len(r.successes) for r in never if len(r.successes) < PAPER_EPISODES)
                within = "" if not short else f", {short[0]}" + (f"-{short[-1]}" if short[-1] != short[0] else "") + \
                    f" of the paper's {PAPER_EPISODES:,} episodes"
                text += f" ({len(never)}/{len(runs)} never{within})"
            if paper is not None and values:
                p = paper_entry(*paper, label, task)
                text += "" if p is None else f" vs {p[0]:.0f} ± {p[1]:.0f} ({np.mean(values) - p[0]:+.0f})"
            row.append(text)
        table.append(row)
    if not table:
        return ""
    return f"### {title}\n\n" + markdown(["Setting"] + columns, table)


# Figures
def colors(exp_names: list) -> dict:
    """FuD-RL in reds, FuRL in blues, SAC in green (Fig. 4); anything else from tab10."""
    import matplotlib

    out = {}
    for prefix, cmap in (("fudrl", "Reds"), ("furl", "Blues")):
        members = [e for e in exp_names if family(e) == prefix]
        for i, e in enumerate(members):
            out[e] = matplotlib.colormaps[cmap](0.45 + 0.5 * (i + 1) / (len(members) + 1))
    others = itertools.cycle(matplotlib.colormaps["tab10"].colors)  # in turn, from tab:blue on, however many
    for e in exp_names:
        if e not in out:
            out[e] = "tab:green" if family(e) == "sac" else next(others)
    return out


def family(exp_name: str) -> Optional[str]:
    """The method of a kit exp name, whose colours Fig. 4 uses: "fudrl", "furl", "sac", or None."""
    prefix = exp_name.split("_")[0]
    return prefix if prefix in ("fudrl", "furl") else "sac" if exp_name == "sac" else None


def mean_curve(runs: list, w: int) -> tuple:
    """Over seeds, episode by episode: (x = mean end step, mean, min and max of RAS(e; w), seeds with episode e);
    short runs drop out."""
    n = max(len(r.successes) for r in runs)
    ras = np.full((len(runs), n), np.nan)
    steps = np.full((len(runs), n), np.nan)
    for i, r in enumerate(runs):
        ras[i, : len(r.successes)] = running_average_success(r.successes, w)
        steps[i, : len(r.end_steps)] = r.end_steps
    return np.nanmean(steps, 0), np.nanmean(ras, 0), np.nanmin(ras, 0), np.nanmax(ras, 0), (~np.isnan(ras)).sum(0)


MARKERS = ["o", "s", "^", "D", "v", "P", "X", "*"]
FAMILIES = {"fudrl": "FuD-RL in reds", "furl": "FuRL in blues", "sac": "SAC in green"}


def seeds_text(counts) -> str:
    low, high = min(counts), max(counts)
    return f"{low} seed{'s' if high > 1 else ''}" if low == high else f"{low}-{high} seeds"


def curves_figure(settings: dict, exp_names: list, tasks: list, w: int, name: str, per_seed: bool = False,
                  max_cols: int = 3):
    """Running-average success against env steps, one panel per task; TTFS as vertical lines; None if nothing to plot.

    per_seed: one line per seed (shades of blue) with grey TTFS lines, a seed without a success said so (Fig. 3);
    else one line per setting, the mean over seeds with a band from the lowest to the highest seed where two or more
    seeds have the episode, and a dashed line at the setting's mean TTFS step (Fig. 4). Each setting has its own
    marker, and a panel names the settings whose curves are identical (one hides the other). The title says what is
    plotted: the settings and their numbers of seeds.
    """
    import matplotlib
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    exp_names = [e for e in exp_names if any(settings.get(e, {}).get(t) for t in tasks)]
    tasks = [t for t in tasks if any(settings.get(e, {}).get(t) for e in exp_names)]
    if not tasks:
        return None
    ncols = min(max_cols, len(tasks))
    nrows = -(-len(tasks) // ncols)
    width = max(4.5 * ncols, 7)
    fig, axes = plt.subplots(nrows, ncols, figsize=(width, 3.2 * nrows + 1.0), squeeze=False, layout="constrained")
    color = colors(exp_names)
    seeds = {}  # setting -> numbers of seeds plotted, one per panel
    handles, ttfs_drawn, band_drawn = {}, False, False
    for ax, task in zip(axes.flat, tasks):
        curves = {}
        for i, e in enumerate(exp_names):
            runs = [r for r in settings.get(e, {}).get(task, []) if r.successes]
            if not runs:
                continue
            seeds.setdefault(e, []).append(len(runs))
            if per_seed:
                for j, r in enumerate(runs):
                    shade = matplotlib.colormaps["Blues"](0.45 + 0.5 * (j + 1) / (len(runs) + 1))
                    label = f"seed {r.seed}" if any(r.successes) else \
                        f"seed {r.seed}: no success in {len(r.successes)} episodes"
                    line, = ax.plot(r.end_steps, 100 * running_average_success(r.successes, w), color=shade, lw=1,
                                    marker=MARKERS[j % len(MARKERS)], markevery=max(1, len(r.successes) // 8))
                    handles.setdefault(label, line)
                    if r.ttfs_step() is not None:
                        ax.axvline(r.ttfs_step(), color="grey", lw=0.8)
                        ttfs_drawn = True
                none = [f"seed {r.seed}" for r in runs if not any(r.successes)]
                if none:
                    ax.text(0.02, 0.95, "no success: " + ", ".join(none), transform=ax.transAxes, fontsize=8,
                            va="top")
                continue
            x, y, low, high, count = mean_curve(runs, w)
            every = max(1, len(x) // 8)
            line, = ax.plot(x, 100 * y, color=color[e], lw=1.5, marker=MARKERS[i % len(MARKERS)],
                            markevery=(i * max(1, every // len(exp_names)) % every, every), markersize=5)
            handles.setdefault(e, line)
            spread = count >= 2
            if spread.any():
                ax.fill_between(x, 100 * low, 100 * high, where=spread, color=color[e], alpha=0.2, lw=0)
                band_drawn = True
            ttfs_steps = [r.ttfs_step() for r in runs if r.ttfs_step() is not None]
            if ttfs_steps:
                ax.axvline(np.mean(ttfs_steps), color=color[e], lw=0.8, ls="--")
                ttfs_drawn = True
            curves[e] = (x, y)
        same = [f"{a} = {b}" for k, (a, (xa, ya)) in enumerate(curves.items()) for b, (xb, yb) in
                list(curves.items())[k + 1:] if np.array_equal(xa, xb) and np.array_equal(ya, yb)]
        if same:
            ax.text(0.02, 0.95, "same curve: " + "; ".join(same), transform=ax.transAxes, fontsize=7, va="top")
        ax.set_title(task)
        ax.set_xlabel("env steps")
        ax.set_ylabel(f"RAS (%), w={w}")
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
    for ax in axes.flat[len(tasks):]:
        ax.axis("off")
    labels = {f"{e} ({seeds_text(seeds[e])})" if e in seeds else e: h for e, h in handles.items()}
    if ttfs_drawn:
        labels["TTFS (first success)" if per_seed else "mean TTFS step"] = Line2D(
            [], [], color="grey", lw=0.8, ls="-" if per_seed else "--")
    if band_drawn:
        labels["lowest to highest seed"] = Patch(color="grey", alpha=0.2)
    axes.flat[0].legend(labels.values(), labels.keys(), fontsize=7)
    lines = [f"{name}: running-average success (w = {w}), "]
    if per_seed:
        lines[0] += f"one line per seed, {seeds_text([n for ns in seeds.values() for n in ns])}"
    else:
        families = [text for prefix, text in FAMILIES.items() if any(family(e) == prefix for e in seeds)]
        lines[0] += ", ".join(["mean over seeds"] + (["band: lowest to highest seed"] if band_drawn else []) + families)
        lines.append("; ".join(f"{e}: {seeds_text(n)}" for e, n in seeds.items()))
    fig.suptitle("\n".join(textwrap.fill(line, int(11 * width)) for line in lines), fontsize=10)
    return fig


def plot_curves(settings: dict, exp_names: list, tasks: list, w: int, path: Path, name: str, per_seed: bool = False,
                max_cols: int = 3) -> Optional[Path]:
    """curves_figure saved to path; None if nothing to plot."""
    fig = curves_figure(settings, exp_names, tasks, w, name, per_seed, max_cols)
    return None if fig is None else save(fig, path)


def save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def read_trace(path: Path) -> dict:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) for r in rows]) for k in ("step", "r_P", "r_D")}


def trace_paths(run: RunRecord) -> dict:
    """The run's Fig. 6 traces that exist and carry r_D (FuRL runs trace r_P only): {"positive": path, ...}."""
    out = {}
    for kind, name in (("positive", "success"), ("negative", "failure")):
        path = run.path / "traces" / f"last_{name}.csv"
        if path.is_file():
            with open(path) as f:
                if "r_D" in f.readline().strip().split(","):
                    out[kind] = path
    return out


def has_traces(run: RunRecord) -> bool:
    """Both Fig. 6 traces, with an r_D column."""
    return len(trace_paths(run)) == 2


def find_trace_run(runs: dict, exp_name: str, task: str, seed: Optional[int]) -> Optional[RunRecord]:
    """The run of Fig. 6: the requested setting (lowest seed), else the first run that has both traces."""
    both = [r for _, r in sorted(runs.items()) if has_traces(r)]
    some = [r for _, r in sorted(runs.items()) if trace_paths(r)]  # a run without a success has no positive trace
    for have in (both, some):
        wanted = [r for r in have if r.exp_name == exp_name and r.task == task and seed in (None, r.seed)]
        if wanted or have:
            return (wanted or have)[0]
    return None


def read_traces(run: RunRecord) -> dict:
    return {kind: read_trace(path) for kind, path in trace_paths(run).items()}


def high_rd_counts(traces: dict, threshold: float) -> dict:
    """The directional diagnostic (Section V-F): steps with r_D above the threshold, per episode."""
    return {kind: int((t["r_D"] > threshold).sum()) for kind, t in traces.items()}


ZOOM_BELOW = 0.2  # a cosine trace spanning less than this gets a zoomed inset beside the fixed [-1, 1] axis


def cosine_axis(ax, series: list, name: str) -> None:
    """ax on the cosines' whole range [-1, 1]; where the traces span less than ZOOM_BELOW, an inset zooms in on them
    and its title gives the range, so that noise is not read as a swing."""
    ax.set_ylim(-1.05, 1.05)
    ax.set_ylabel(f"{name} (cosine)")
    values = np.concatenate([y for _, y, _ in series])
    low, high = float(values.min()), float(values.max())
    if high - low >= ZOOM_BELOW:
        return
    inset = ax.inset_axes([0.55, 0.08 if low > 0 else 0.55, 0.43, 0.37])
    for x, y, c in series:
        inset.plot(x, y, color=c, lw=0.8)
    pad = max(0.1 * (high - low), 1e-6)
    inset.set_ylim(low - pad, high + pad)
    inset.ticklabel_format(axis="y", useOffset=False)
    inset.tick_params(labelsize=6)
    inset.set_title(f"zoom: {name} from {low:.4g} to {high:.4g} (range {high - low:.2g})", fontsize=7)


def traces_figure(run: RunRecord, traces: dict, threshold: float):
    """Fig. 6: r_P and r_D along the last positive and the last negative episode of a run."""
    import matplotlib.pyplot as plt

    high = high_rd_counts(traces, threshold)
    fig, (ax_p, ax_d) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    series = {"r_P": [], "r_D": []}
    for (kind, t), c in zip(traces.items(), ["tab:blue", "tab:orange"]):
        ax_p.plot(t["step"], t["r_P"], color=c, lw=1, label=f"{kind} episode")
        label = f"{kind} episode: {high[kind]} steps with r_D > {threshold}"
        ax_d.plot(t["step"], t["r_D"], color=c, lw=1, label=label)
        for name in series:
            series[name].append((t["step"], t[name], c))
    ax_d.axhline(threshold, color="grey", lw=0.8, ls="--")
    cosine_axis(ax_p, series["r_P"], "r_P")
    cosine_axis(ax_d, series["r_D"], "r_D")
    ax_d.set_xlabel("step in episode")
    ax_p.legend(fontsize=8, loc="upper left")
    ax_d.legend(fontsize=8, loc="upper left")
    counts = ", ".join(f"{kind} episode {n}" for kind, n in high.items())
    missing = [kind for kind in ("positive", "negative") if kind not in traces]
    counts += "".join(f"; no {kind} episode" + (" (the run had no success)" if kind == "positive" else "")
                      for kind in missing)
    ax_p.set_title(f"Fig. 6: {run.task}, {run.exp_name}, seed {run.seed}\nhigh-r_D steps: {counts}", fontsize=10)
    fig.tight_layout()
    return fig


def write_figures(settings: dict, others: dict, run6: Optional[RunRecord], out: Path, w: int, threshold: float) -> str:
    """Figs. 3, 4 and 6, and one set of curves per RAS table; returns the Markdown that shows them."""
    import matplotlib

    matplotlib.use("Agg")
    tasks = TASKS + sorted({t for by_task in settings.values() for t in by_task} - set(TASKS))  # the paper's first
    figures = [
        plot_curves(settings, FIG3_EXPS, tasks, w, out / "fig3.png", "Fig. 3: FuRL rho=0.05 from scratch",
                    per_seed=True),
        plot_curves(settings, FIG4_EXPS, list(FIG4_TASKS), w, out / "fig4.png", "Fig. 4", max_cols=1),
    ]
    for table_id, (title, _, rows) in TABLES.items():
        if table_id != "table1":
            figures.append(plot_curves(settings, list(rows), tasks, w, out / f"curves_{table_id}.png",
                                       title.split(",")[0]))
    if others:
        figures.append(plot_curves(settings, list(others), tasks, w, out / "curves_other.png", "Other settings"))
    if run6 is not None:
        figures.append(save(traces_figure(run6, read_traces(run6), threshold), out / "fig6.png"))
    return "### Figures\n\n" + "\n".join(f"![{f.stem}]({f.name})" for f in figures if f is not None)


def build_report(runs: dict, out: Path, budget: Optional[int], w: int, threshold: float, compare: bool,
                 paper: dict, fig6: tuple, figures: bool = True, skipped: int = 0) -> str:
    """report.md in out (and the figures unless figures=False); returns its text."""
    out.mkdir(parents=True, exist_ok=True)
    settings = by_setting(runs)
    budget_text = {"paper": "the task's budget of the paper (" + ", ".join(f"{t} {b / 1000:g}k" for t, b in
                   PAPER_BUDGETS.items()) + " steps; 500k for other tasks)", None: "each run's --total-timesteps",
                   "run": "each run's --total-timesteps"}.get(budget, f"{budget} steps")  # fmt: skip
    sections = [f"# FuD-RL reproduction: Section V\n\nRuns: {len(runs)}. RAS at the episode ending closest to "
                f"{budget_text}, w = {w} episodes; mean over seeds. Best entry of each column in **bold**, where "
                "the column's runs are scored at one step. `(short: 2k of 200k)`: the runs ended before the budget "
                "(at 2k steps, the budget 200k) and are scored at their last episode; `(at 2k)`: the step the runs "
                "are scored at, where the column's cells, the cell's seeds or the row's runs differ."
                + (" Cells read `ours vs paper (ours - paper)` where ours is the paper's metric (RAS at the paper's "
                   "budget for the task, and Avg over its six tasks), else `(paper P)`, without a difference."
                   if compare else "")
                + (f" Skipped: {skipped} folder{'s' if skipped != 1 else ''} that could not be read as runs (the "
                   "report's warnings name them)." if skipped else "")]

    for table_id, (title, key, rows) in TABLES.items():
        cmp = (paper, key) if compare else None
        text = ttfs_table(title, rows, settings, cmp) if table_id == "table1" else \
            ras_table(title, rows, settings, budget, w, cmp)
        if text:
            sections.append(text)
    known = {e for _, _, rows in TABLES.values() for e in rows}
    others = {e: e for e in settings if e not in known}
    if others:
        text = ras_table("Other settings, RAS (%)", others, settings, budget, w)
        defaults = sorted(e for e in others if e in SCRIPT_NAMES)
        if defaults:
            text += ("\n\n" + ", ".join(f"`{e}`" for e in defaults) + ": runs under a script's default exp name "
                     "that are no row of the kit (without --preload-positives, with other flag values, or unfinished): "
                     "the paper's rows of those scripts are Stage-2 runs (50 preloaded positive trajectories).")
        sections.append(text)
    renamed = sorted((r for r in runs.values() if r.named_as), key=lambda r: (r.exp_name, r.task, r.seed))
    if renamed:
        sections.append("### Runs under a script's default exp name\n\nEach is in the row its script and flags "
                        "make:\n\n" + "\n".join(f"- `{r.named_as}` as `{r.exp_name}`: {r.task} seed {r.seed} "
                                                 f"(`{r.path.name}`)" for r in renamed))

    run6 = find_trace_run(runs, *fig6)
    if run6 is not None:
        high = high_rd_counts(read_traces(run6), threshold)
        p = paper["fig6_high_rd_steps"] if compare else {}
        text = (f"### Fig. 6. High-r_D steps (r_D > {threshold}), {run6.task} `{run6.exp_name}` seed {run6.seed}"
                "\n\n" + ", ".join(f"{kind} episode: " + (f"{high[kind]}" if kind in high else "none" + (
                    " (the run had no success)" if kind == "positive" else "")) + (
                    f" (paper: {p[kind]})" if p else "") for kind in ("positive", "negative")))
        if p:
            text += f"; the paper's counts are of {p['_settings']}"
        sections.append(text)
    if figures:
        sections.append(write_figures(settings, others, run6, out, w, threshold))

    unfinished = sorted((r for r in runs.values() if r.summary is None), key=lambda r: r.path.name)
    if unfinished:
        sections.append("### Unfinished runs (no summary.json; read from episodes.csv)\n\n" + "\n".join(
            f"- `{r.path.name}`: {len(r.successes)} episodes, last step {r.end_steps[-1] if r.end_steps else 0}"
            for r in unfinished))
    report = "\n\n".join(sections) + "\n"
    (out / "report.md").write_text(report)
    return report


def budget_arg(text: str):
    if text in ("paper", "run"):
        return text
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected paper, run or a number of steps, got {text!r}")
    if value <= 0:
        raise argparse.ArgumentTypeError(f"the budget must be positive, got {value}")
    return value


class DefaultsHelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """--help shows each option's default, except where there is none (None, a flag's False) or the help says it."""

    def _get_help_string(self, action):
        if action.default in (None, False) or "default" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


def main(argv=None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=DefaultsHelpFormatter)
    parser.add_argument("--runs", type=Path, default=Path("runs"), help="folder searched for run folders")
    parser.add_argument("--out", type=Path, default=HERE / "out", help="folder for report.md and the figures")
    parser.add_argument("--budget", type=budget_arg, default="paper",
                        help="step budget of RAS: `paper` (default: each task's budget of the paper's Sec. V-C, as the "
                             "authors' analysis code: " + ", ".join(f"{t} {b:,}" for t, b in PAPER_BUDGETS.items())
                             + f"), `run` (each run's --total-timesteps; {DEFAULT_BUDGET:,} without summary.json) "
                             "or a number of steps")
    parser.add_argument("--window", type=int, default=150, help="RAS window w in episodes")
    parser.add_argument("--threshold", type=float, default=0.5, help="r_D above this counts as high (Fig. 6)")
    parser.add_argument("--compare", action="store_true",
                        help="put the paper's numbers and the differences next to ours")
    parser.add_argument("--no-figures", action="store_true", help="write the tables only")
    parser.add_argument("--paper", type=Path, default=HERE / "paper_tables.json", help="the paper's numbers")
    parser.add_argument("--fig6-exp", default="fudrl_rho0.05_lam80", help="setting of the Fig. 6 traces")
    parser.add_argument("--fig6-task", default="door-open", help="task of the Fig. 6 traces")
    parser.add_argument("--fig6-seed", type=int, default=None, help="seed of the Fig. 6 traces (default: lowest)")
    args = parser.parse_args(argv)
    if args.window <= 0:
        parser.error("--window must be positive")

    runs, skipped = load_runs(args.runs)
    if not runs:
        sys.exit(f"error: no run folders (episodes.csv or summary.json) under {args.runs}"
                 + (f" that can be read ({skipped} skipped)" if skipped else ""))
    paper = json.loads(args.paper.read_text())
    report = build_report(runs, args.out, args.budget, args.window, args.threshold, args.compare, paper,
                          (args.fig6_exp, args.fig6_task, args.fig6_seed), figures=not args.no_figures,
                          skipped=skipped)
    print(report)
    short = short_runs(runs, args.budget)
    if short:
        print(f"warning: {len(short)} run{'s' if len(short) != 1 else ''} ended before the budget and "
              f"{'are' if len(short) != 1 else 'is'} scored at the last episode (cells marked `short`):\n  "
              + "\n  ".join(short), file=sys.stderr)
    print(f"wrote {args.out / 'report.md'}", file=sys.stderr)
    if skipped:
        print(f"skipped {skipped} of {skipped + len(runs)} folders: not readable runs (see the warnings above)",
              file=sys.stderr)
    return report


if __name__ == "__main__":
    main()
