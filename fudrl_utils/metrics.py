"""The paper's metrics (Section V-C), written once for the runs (summary.json, the console) and for the report
(benchmark/report.py, which needs no torch: this module imports NumPy only).

RAS(e; w) = (1/w) sum_{i=e-w+1}^{e} z_i, the running average success over the last w episodes (clipped at the
first), read at the episode that ends closest to a step budget; TTFS = min{i | z_i = 1}, the 1-based index of the
first successful episode. The per-task budgets are `ras_budgets` of benchmark/paper_tables.json.
"""
import json
from pathlib import Path
from typing import Optional

import numpy as np

PAPER_TABLES = Path(__file__).resolve().parents[1] / "benchmark" / "paper_tables.json"


def load_paper_budgets(path: Path = PAPER_TABLES) -> dict:
    """RAS "at a fixed timestep budget, varying by task difficulty" (Sec. V-C): {task: steps}; the paper names no
    numbers, these are the authors' analysis code's (paper_tables.json says where they come from)."""
    budgets = json.loads(Path(path).read_text())["ras_budgets"]
    return {task: int(steps) for task, steps in budgets.items() if not task.startswith("_")}


PAPER_RAS_BUDGETS = load_paper_budgets()


def running_average_success(successes: list, w: int) -> np.ndarray:
    """RAS(e; w) for every episode e, the window clipped at i >= 1."""
    z = np.asarray(successes, dtype=np.float64)
    total = np.concatenate([[0.0], np.cumsum(z)])  # total[e] = z_1 + ... + z_e
    e = np.arange(1, len(z) + 1)
    first = np.maximum(e - w, 0)
    return (total[e] - total[first]) / (e - first)


def budget_episode(end_steps: list, budget: int) -> int:
    """0-based index of the episode whose end step is closest to the budget (the earlier one on a tie)."""
    return int(np.argmin(np.abs(np.asarray(end_steps) - budget)))


def ras_at_budget(end_steps: list, successes: list, budget: int, w: int) -> Optional[float]:
    """RAS at the episode whose end step is closest to the budget; None without episodes."""
    if not successes:
        return None
    return float(running_average_success(successes, w)[budget_episode(end_steps, budget)])


def time_to_first_success(successes: list) -> Optional[int]:
    """TTFS, 1-based; None if the run never succeeded."""
    return next((i + 1 for i, z in enumerate(successes) if z), None)
