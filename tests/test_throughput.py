"""benchmark/throughput.py: a quick run of one tiny configuration, the timers' bookkeeping, the positives file."""
import importlib.util
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from conftest import run_python  # noqa: E402  (one torch thread unless OMP_NUM_THREADS says otherwise)

spec = importlib.util.spec_from_file_location("throughput", ROOT / "benchmark" / "throughput.py")
throughput = importlib.util.module_from_spec(spec)
spec.loader.exec_module(throughput)

COLUMNS = ["config", "device", "stage", "steps/s", "total ms", "env", "render", "VLM", "act", "SAC", "upd/step",
           "heads", "buffer", "other", "learn%", "max RSS MB", "CUDA peak MB", "B/trans", "GB@500k"]  # fmt: skip


def table_rows(stdout: str) -> list:
    lines = [line for line in stdout.splitlines() if line.startswith("| ")]
    return [[cell.strip() for cell in line.strip("|").split("|")] for line in lines]


def test_quick_run_prints_the_table(tmp_path):
    steps = 10
    proc = run_python(
        ROOT / "benchmark" / "throughput.py",
        *("--configs", "fudrl-tiny-fast", "--steps", steps, "--warmup", 2, "--learning-starts", 10),
        *("--output-dir", tmp_path / "runs", "--json", tmp_path / "figures.json"),
        timeout=240,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    header, rule, *rows = table_rows(proc.stdout)
    assert header == COLUMNS
    assert len(rows) == 1
    row = dict(zip(header, rows[0]))
    assert (row["config"], row["device"], row["stage"]) == ("fudrl-tiny-fast", "cpu", "1")
    for column in ("steps/s", "total ms", "env", "render", "VLM", "act", "SAC", "heads", "buffer", "max RSS MB",
                   "B/trans", "GB@500k"):  # fmt: skip
        assert float(row[column]) > 0, (column, row[column])
    assert float(row["upd/step"]) == 2.0  # Stage 1 from scratch: the relay agent updates too
    assert "Targets:" in proc.stdout and "fp16 replay buffer at 500k LIV" in proc.stdout

    result = json.loads((tmp_path / "figures.json").read_text())["results"][0]
    ms = result["ms"]
    assert ms["other"] > -1e-6  # the columns are disjoint parts of the window
    assert abs(sum(ms[c] for c in throughput.CATEGORIES) + ms["other"] - ms["total"]) < 1e-6
    assert abs(result["steps_per_s"] - 1000 / ms["total"]) < 1e-6 * result["steps_per_s"]
    assert result["calls"]["env.step"] == steps and result["calls"]["SAC.update"] == 2 * steps
    assert result["calls"]["VLM.encode_images"] == steps and result["calls"]["FrameRenderer.__call__"] == steps
    assert result["emb_dim"] == 64 and result["buffer_size"] == 500_000
    assert 1.1 < result["replay_gb_500k_liv"] < 1.3  # fp16 embeddings: about 2.4 kB a transition


def test_profiler_windows_and_exclusive_times():
    syncs = []
    prof = throughput.Profiler(start=2, steps=3, plain_window=True, sync=lambda: syncs.append(1))
    prof.has_heads = True

    class Env:
        def step(self, action):
            time.sleep(0.002)

        def reset(self):
            pass

    env = prof.timed_env(Env())
    sample_idx = prof.timed("ReplayBuffer.sample_idx", "buffer", lambda: None, opens_span=True)
    emb_k = prof.timed("EmbeddingReplayBuffer.emb_k", "buffer", lambda: time.sleep(0.02))
    update = prof.timed("SAC.update", "sac", lambda: time.sleep(0.003))
    for _ in range(2 + 2 * 3 + 1):  # before the window, the timed window, the untimed one, the closing step
        env.step(None)
        sample_idx()
        emb_k()
        time.sleep(0.002)  # head work: between the sampling and the agent's update
        update()
        update()
        time.sleep(0.001)  # logging: other

    assert len(prof.marks) == 3 and syncs
    assert prof.calls["env.step"] == 3 and prof.calls["SAC.update"] == 6 and prof.calls["ReplayBuffer.sample_idx"] == 3
    t = prof.totals
    assert t["env"] >= 3 * 0.002 and t["sac"] >= 6 * 0.003 and t["buffer"] >= 3 * 0.02
    assert 3 * 0.002 <= t["heads"] < 3 * 0.02  # the span excludes emb_k, which ran inside it
    assert sum(t.values()) + 3 * 0.001 <= prof.marks[1] - prof.marks[0]
    assert prof.marks[2] - prof.marks[1] > 3 * (0.002 + 0.02 + 0.002 + 0.006)


def test_synthetic_positives_load_in_the_script(tmp_path):
    import sac_fudrl

    path = throughput.write_synthetic_positives(tmp_path / "p.npz", "random:tiny", "fast", 64)
    data = sac_fudrl.load_positives(str(path), "door-open", 0, 6, vlm="random:tiny")
    assert len(data["episodes"]) == 6
    for e in data["episodes"]:
        assert e["emb"].shape == (500, 64) and e["emb"].dtype.name == "float16" and e["reset_emb"].shape == (64,)
        assert not e["success"][:60].any() and e["success"][60:].all()
    sac_fudrl.check_positives_pipeline(data["meta"], sac_fudrl.Args(vlm="random:tiny", render_quality="fast"))
