"""benchmark/report.py on synthetic run folders whose RAS and TTFS are worked out by hand."""
import csv
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
_spec = importlib.util.spec_from_file_location("report", ROOT / "benchmark" / "report.py")
report = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(report)

EP_LEN = 500


def make_run(root: Path, task: str, exp_name: str, seed: int, successes: list, finished: bool = True,
             unix_time: int = 1_700_000_000, budget: int = 2000, w: int = 2, traces: dict = None) -> Path:
    """A run folder as the sac_*.py scripts write it: 500-step episodes with the given successes."""
    run_dir = root / f"{task}__{exp_name}__{seed}__{unix_time}"
    run_dir.mkdir(parents=True)
    with open(run_dir / "episodes.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["global_step", "episode", "success", "first_success_step", "episodic_return", "wall_time"])
        for i, z in enumerate(successes):
            writer.writerow([(i + 1) * EP_LEN, i + 1, z, 7 if z else "", -493.0 if z else -500.0, i])
    if finished:
        end_steps = [(i + 1) * EP_LEN for i in range(len(successes))]
        summary = {
            "args": {"task": task, "seed": seed, "exp_name": exp_name, "total_timesteps": budget},
            "episodes": len(successes),
            "ras_at_budget": report.ras_at_budget(end_steps, successes, budget, w),
            "ras_window": w,
            "ttfs": report.time_to_first_success(successes),
            "sps": 100.0,
        }
        (run_dir / "summary.json").write_text(json.dumps(summary))
    for name, r_D in (traces or {}).items():
        (run_dir / "traces").mkdir(exist_ok=True)
        with open(run_dir / "traces" / f"{name}.csv", "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["step", "r_P", "r_D", "success"])
            for t, d in enumerate(r_D):
                writer.writerow([t + 1, t / len(r_D), d, int(name == "last_success" and t == len(r_D) - 1)])
    return run_dir


def table_row(text: str, label: str) -> list:
    """The cells of the Markdown row that starts with `label`."""
    line = next(line for line in text.splitlines() if line.startswith(f"| {label}"))
    return [c.strip() for c in line.strip("|").split("|")][1:]


def test_ras_and_ttfs_hand_worked():
    end_steps, z = [500, 1000, 1500, 2000], [0, 1, 1, 0]
    # budget 2000 -> episode 4 ends there; w=2 -> episodes 3, 4 -> (1 + 0) / 2
    assert report.ras_at_budget(end_steps, z, 2000, 2) == 0.5
    # budget 1400 -> episode 3 (ends 100 away); episodes 2, 3 -> (1 + 1) / 2
    assert report.ras_at_budget(end_steps, z, 1400, 2) == 1.0
    # budget 1250 -> tie between episodes 2 and 3, the earlier wins; episodes 1, 2 -> (0 + 1) / 2
    assert report.ras_at_budget(end_steps, z, 1250, 2) == 0.5
    # w=150 at episode 3 is clipped at the first episode: (0 + 1 + 1) / 3
    assert report.ras_at_budget(end_steps, z, 1500, 150) == pytest.approx(2 / 3)
    # a budget beyond the last episode takes the last one: (0 + 1 + 1 + 0) / 4
    assert report.ras_at_budget(end_steps, z, 10**6, 150) == 0.5
    assert report.ras_at_budget([], [], 2000, 2) is None
    assert report.time_to_first_success(z) == 2
    assert report.time_to_first_success([1]) == 1
    assert report.time_to_first_success([0, 0]) is None


def test_metrics_agree_with_the_training_scripts():
    try:  # the scripts' metrics: in fudrl_utils/records.py, or (older layout) in each script
        from fudrl_utils import records as scripts
    except ImportError:
        scripts = pytest.importorskip("sac_baseline")
    z = list(np.random.default_rng(0).integers(0, 2, 400))
    steps = [(i + 1) * EP_LEN for i in range(len(z))]
    for w, budget in [(150, 200_000), (7, 1234), (1, 500)]:
        assert report.ras_at_budget(steps, z, budget, w) == pytest.approx(scripts.ras_at_budget(steps, z, budget, w))
        assert np.allclose(report.running_average_success(z, w), scripts.running_average_success(z, w))
    assert report.time_to_first_success(z) == scripts.time_to_first_success(z)


@pytest.fixture(scope="module")
def runs_root(tmp_path_factory):
    """Table III cells, w=2, budget 2000 (4 episodes): RAS = mean of episodes 3 and 4.

    sac    door-open: seed 0 [0,1,1,0] -> 0.5, seed 1 [0,0,0,1] -> 0.5   => 50.0
    sac    push:      seed 0 [0,0,0,0] -> 0.0, seed 1 [0,0,1,1] -> 1.0   => 50.0    Avg 50.0
    lam=80 door-open: seed 0 [0,1,1,1] -> 1.0, seed 1 [0,0,1,1] -> 1.0   => 100.0
    lam=80 push:      seed 0 [0,0,1,0] -> 0.5, seed 1 [0,0,0,0] -> 0.0   => 25.0    Avg 62.5
    FuRL   door-open: seed 0 [0,0,1,0] -> 0.5                            => 50.0    Avg 50.0
    Bold: door-open 100.0 (lam=80), push 50.0 (sac), Avg 62.5 (lam=80).
    """
    root = tmp_path_factory.mktemp("report") / "runs"
    make_run(root, "door-open", "sac", 0, [0, 1, 1, 0])
    make_run(root, "door-open", "sac", 1, [0, 0, 0, 1], finished=False)  # read from folder name + csv
    make_run(root, "push", "sac", 0, [0, 0, 0, 0])
    make_run(root, "push", "sac", 1, [0, 0, 1, 1])
    # Fig. 6: r_D > 0.5 on 7 steps of the positive episode and 1 of the negative (0.5 itself is not high)
    make_run(root, "door-open", "fudrl_rho0.05_lam80", 0, [0, 1, 1, 1], traces={
        "last_success": [0.9] * 7 + [0.1] * 3,
        "last_failure": [0.6, 0.5, 0.4, 0.0, -0.3],
    })
    make_run(root, "door-open", "fudrl_rho0.05_lam80", 1, [0, 0, 1, 1])
    furl = make_run(root, "door-open", "furl_rho1.0", 0, [0, 0, 1, 0])  # FuRL traces hold r_P only
    (furl / "traces").mkdir()
    for name in ("last_success", "last_failure"):
        (furl / "traces" / f"{name}.csv").write_text("step,r_P,success\n1,0.5,0\n")
    make_run(root, "push", "fudrl_rho0.05_lam80", 0, [0, 0, 1, 0])
    make_run(root, "push", "fudrl_rho0.05_lam80", 1, [0, 0, 0, 0], finished=False)
    # an older run of the same key is replaced by the newer one
    make_run(root, "push", "fudrl_rho0.05_lam80", 0, [1, 1, 1, 1], unix_time=1_600_000_000)

    # Table I, 8 episodes: door-open TTFS 2 and 6, seed 2 never -> mean 4, std (ddof 0) |6 - 2| / 2 = 2
    #                      push TTFS 3 and 3 -> 3 ± 0
    make_run(root, "door-open", "furl_scratch_rho0.05", 0, [0, 1, 0, 0, 0, 0, 0, 0], budget=4000)
    make_run(root, "door-open", "furl_scratch_rho0.05", 1, [0, 0, 0, 0, 0, 1, 1, 0], budget=4000)
    make_run(root, "door-open", "furl_scratch_rho0.05", 2, [0] * 8, budget=4000)
    make_run(root, "push", "furl_scratch_rho0.05", 0, [0, 0, 1, 0, 1, 0, 0, 0], budget=4000)
    make_run(root, "push", "furl_scratch_rho0.05", 1, [0, 0, 1, 1, 1, 1, 1, 1], budget=4000)

    return root


@pytest.fixture(scope="module")
def text(runs_root):
    """The report with its figures, made once for the tests below."""
    return report.main(["--runs", str(runs_root), "--out", str(runs_root.parent / "out"), "--window", "2",
                        "--budget", "2000"])


def test_ras_table_values_and_best_marking(text):
    table3 = text.split("### Table III")[1].split("###")[0]
    assert "| Setting | door-open | push | Avg | seeds |" in table3
    assert table_row(text, "SAC (`sac`)") == ["50.0", "**50.0**", "50.0 (2/6 tasks)", "2"]
    assert table_row(text, "FuD-RL lam=80 (`fudrl_rho0.05_lam80`)") == [
        "**100.0**", "25.0", "**62.5** (2/6 tasks)", "2"]
    assert table_row(text, "FuRL rho=1.0 (`furl_rho1.0`)") == ["50.0", "", "50.0 (1/6 tasks)", "1"]
    # Table IV has only its "specific" row here (lam=80), so nothing is bold
    assert table_row(text, "specific (`fudrl_rho0.05_lam80`)")[:2] == ["100.0", "25.0"]


def test_ttfs_table_mean_and_std(text):
    assert table_row(text, "FuRL rho=0.05 (`furl_scratch_rho0.05`)") == ["4 ± 2 (1/3 never)", "3 ± 0"]


def test_unfinished_and_duplicate_runs(text):
    unfinished = text.split("### Unfinished runs")[1]
    assert "door-open__sac__1__1700000000" in unfinished and "push__fudrl_rho0.05_lam80__1__" in unfinished
    assert "4 episodes, last step 2000" in unfinished
    # the older push seed-0 run ([1,1,1,1] -> RAS 1.0) would make push 50.0; the newer one gives 25.0
    assert table_row(text, "FuD-RL lam=80 (`fudrl_rho0.05_lam80`)")[1] == "25.0"


def test_figures_are_written(runs_root, text):
    out = runs_root.parent / "out"
    for name in ("fig3.png", "fig4.png", "fig6.png", "curves_table3.png", "curves_table4.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name
    assert not (out / "curves_table6.png").exists()  # no Table VI runs
    assert "![fig6](fig6.png)" in (out / "report.md").read_text()


def test_fig6_high_rd_counts_and_threshold(runs_root, text, tmp_path):
    assert "positive episode: 7, negative episode: 1" in text
    text = report.main(["--runs", str(runs_root), "--out", str(tmp_path), "--threshold", "0.0", "--no-figures"])
    assert "positive episode: 10, negative episode: 3" in text
    assert not (tmp_path / "fig6.png").exists()
    # asked for a FuRL run, whose traces have no r_D, Fig. 6 falls back to the run that has r_D
    text = report.main(["--runs", str(runs_root), "--out", str(tmp_path), "--fig6-exp", "furl_rho1.0", "--no-figures"])
    assert "door-open `fudrl_rho0.05_lam80` seed 0" in text


@pytest.mark.slow
def test_compare_prints_paper_numbers(runs_root, tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "benchmark" / "report.py"), "--runs", str(runs_root),
                          "--out", str(tmp_path), "--window", "2", "--budget", "2000", "--compare", "--no-figures"],
                         capture_output=True, text=True, check=True).stdout
    # Table III: SAC door-open 50.0 against the paper's 35.2; lam=80 door-open 100.0 against 96.2
    assert table_row(out, "SAC (`sac`)")[0] == "50.0 vs 35.2 (+14.8)"
    assert table_row(out, "FuD-RL lam=80 (`fudrl_rho0.05_lam80`)")[0] == "**100.0** vs 96.2 (+3.8)"
    assert table_row(out, "FuD-RL lam=80 (`fudrl_rho0.05_lam80`)")[2] == "**62.5** (2/6 tasks) vs 78.2 (-15.7)"
    # Table I: door-open 4 ± 2 against the paper's 420 ± 335
    assert table_row(out, "FuRL rho=0.05 (`furl_scratch_rho0.05`)")[0] == "4 ± 2 (1/3 never) vs 420 ± 335 (-416)"
    assert "(paper, door-open rho=0.05 lam=80: 443 and 58)" in out


def test_paper_tables_copy_and_row_mapping():
    ours = json.loads((ROOT / "benchmark" / "paper_tables.json").read_text())
    shared = ROOT.parent / "shared" / "paper" / "paper_tables.json"
    if shared.is_file():
        assert ours == json.loads(shared.read_text())
    for table_id, (_, key, rows) in report.TABLES.items():
        for exp_name, label in rows.items():
            if table_id == "table1":
                assert all(len(ours[key][t]) == 2 for t in report.TASKS)
            else:
                entry = ours[key][label] if label in ours[key] else ours[key]
                want = entry["avg"] if isinstance(entry, dict) else entry
                assert isinstance(want, (int, float)), (table_id, label, entry)
                assert report.paper_entry(ours, key, label, "avg") == want, (table_id, label)


def test_no_runs_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="no run folders"):
        report.main(["--runs", str(tmp_path), "--out", str(tmp_path / "out")])


@pytest.mark.slow
def test_help_shows_the_defaults():
    out = subprocess.run([sys.executable, str(ROOT / "benchmark" / "report.py"), "--help"], capture_output=True,
                         text=True, check=True).stdout
    flat = " ".join(out.split("options:", 1)[1].split())  # the options' help, unwrapped
    for option, default in [("--runs RUNS", "runs"), ("--window WINDOW", "150"), ("--threshold THRESHOLD", "0.5"),
                            ("--fig6-exp FIG6_EXP", "fudrl_rho0.05_lam80"), ("--fig6-task FIG6_TASK", "door-open")]:
        assert option in flat and f"(default: {default})" in flat.split(option, 1)[1].split(" --", 1)[0], option
    assert "paper_tables.json)" in flat and "(default: None)" not in flat and "(default: False)" not in flat


def test_ras_budget_is_the_papers_per_task_budget(tmp_path):
    """Sec. V-C: RAS at a budget that varies by task; window-open's is 100k steps = episode 200 of 500 steps."""
    successes = [0] * 200 + [1] * 300  # 500 episodes, every one after episode 200 a success
    run = report.Run(tmp_path, "x", "window-open", 0, 0, [500 * (i + 1) for i in range(500)], successes, None)
    assert run.budget("paper") == 100_000
    assert run.ras("paper", 150) == 0.0  # episodes 51-200: none succeeded
    assert run.ras("run", 150) == 1.0  # the last 150 of 500 (no summary: 500k)
    assert run.ras(150_000, 150) == pytest.approx(100 / 150)  # episodes 151-300: 100 successes
    door = report.Run(tmp_path, "x", "push", 0, 0, [500 * (i + 1) for i in range(1000)], [0] * 1000, None)
    assert door.budget("paper") == 497_500


def test_summary_records_ras_at_the_papers_budget():
    from fudrl_utils import records

    assert records.PAPER_RAS_BUDGETS == {"drawer-open": 150_000, "door-open": 200_000, "window-open": 100_000,
                                         "window-close": 100_000, "push": 497_500, "button-press-topdown": 200_000}
