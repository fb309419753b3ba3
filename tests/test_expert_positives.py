"""tools/expert_positives.py: a positives file from the scripted expert, through sac_furl.py's own writer, that
the training scripts preload (Stage 2 from the first update)."""
import numpy as np

import sac_fudrl
from conftest import only_run_dir, read_episodes, run_script


def test_expert_file_loads_and_starts_stage2(tmp_path):
    out = tmp_path / "expert.npz"
    proc = run_script("tools/expert_positives.py", "--task", "door-open", "--seed", 0, "--vlm", "random:tiny",
                      "--render-quality", "fast", "--episodes", 2, "--out", out, timeout=240)  # fmt: skip
    assert "RANDOM WEIGHTS" in proc.stdout
    loaded = sac_fudrl.load_positives(str(out), "door-open", 0, 2, vlm="random:tiny")
    assert loaded["meta"]["source"] == "scripted expert" and loaded["meta"]["emb_dim"] == 64
    for ep in loaded["episodes"]:
        assert len(ep["obs"]) == 500 and ep["success"].any()  # a full MetaWorld episode with a success in it
        assert np.all(ep["obs"][:, -3:] == 0)  # the file keeps the agent's (goal-hidden) observation
        np.testing.assert_array_equal(ep["obs"][1:], ep["next_obs"][:-1])  # consecutive transitions of one episode

    runs = tmp_path / "runs"
    proc = run_script("sac_fudrl.py", "--vlm", "random:tiny", "--render-quality", "fast", "--preload-positives", out,
                      "--num-preload", 2, "--total-timesteps", 600, "--learning-starts", 500, "--batch-size", 32,
                      "--output-dir", runs, timeout=240)  # fmt: skip
    assert "preloaded 2 successful episodes (1000 transitions" in proc.stdout
    assert "stage 2" in proc.stdout
    _, rows = read_episodes(only_run_dir(runs))
    assert rows and all(r["stage"] == "2" for r in rows)
