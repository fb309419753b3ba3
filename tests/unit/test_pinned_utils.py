"""fudrl_utils pinned by hand where the suite left a one-line change unseen: a positives file missing one of its two
embedding arrays, a long load error cut at 200 characters, the checkpoint's removal, agent.pt's script path and
embedding size, the memory check's rounding, the progress line's window, and the script loader's bookkeeping."""
import sys
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from conftest import write_positives
from fudrl_utils import checkpoint, checks, positives_file, records, scripts

DIM = 8
STEPS = 500


def without(path, key: str):
    """The .npz file at `path` with its member `key` taken out."""
    with np.load(path, allow_pickle=False) as f:
        data = {k: f[k] for k in f.files if k != key}
    with open(path, "wb") as f:
        np.savez(f, **data)
    return path


@pytest.mark.parametrize("key", ["emb", "reset_emb"])
def test_a_positives_file_missing_either_embedding_array_cannot_preload_a_vlm_run(tmp_path, key, capsys):
    """A VLM run needs both arrays, the frames' embeddings (emb) and the reset frames' (reset_emb): a file lacking
    either one is refused with the one line that names them both, not a KeyError further on."""
    path = without(write_positives(tmp_path / "pos.npz", emb_dim=DIM), key)
    with pytest.raises(SystemExit):
        positives_file.load(str(path), "door-open", 0, None, STEPS, "random:tiny")
    assert capsys.readouterr().err.strip().endswith(
        "holds no embeddings (emb, reset_emb): it cannot preload a VLM run")


def test_a_load_error_is_named_by_its_type_and_its_first_200_characters(tmp_path, monkeypatch, capsys):
    """np.load failing with a 300-character message: the refusal names the exception's type and keeps the first
    200 characters of its text, "(ValueError: " + 200 x + ")"."""
    def broken(*args, **kwargs):
        raise ValueError("x" * 300)

    monkeypatch.setattr(positives_file.np, "load", broken)
    with pytest.raises(SystemExit):
        positives_file.load(str(tmp_path / "pos.npz"), "door-open", 0, None, STEPS, "random:tiny")
    assert capsys.readouterr().err.strip().endswith(f"is not a positives file (ValueError: {'x' * 200})")


def test_removing_a_checkpoint_removes_its_row_files_too(tmp_path):
    """checkpoint.remove takes checkpoint.pt and then the folder of its row files away; the rest of the run folder
    stays."""
    (tmp_path / checkpoint.CHECKPOINT).write_bytes(b"c")
    (tmp_path / checkpoint.ROWS).mkdir()
    (tmp_path / checkpoint.ROWS / "ring.000001.pt").write_bytes(b"r")
    (tmp_path / "episodes.csv").write_text("kept\n")
    checkpoint.remove(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episodes.csv"]


@dataclass
class SavingArgs:
    seed: int = 0
    save_model: bool = True


@pytest.mark.parametrize("inside", [True, False])
def test_agent_pt_names_its_script_from_the_repository_root_or_by_its_full_path(tmp_path, inside):
    """agent.pt records the script that made it as the path from the repository's root (sac_fudrl.py, for
    tools/evaluate.py to find), or, for a script outside the repository, by its absolute path; and the embedding
    size of the dims it was given (8), which the reward heads are rebuilt with."""
    script = scripts.ROOT / "sac_fudrl.py" if inside else tmp_path / "elsewhere" / "my_sac.py"
    saver = checkpoint.Checkpointer(tmp_path, str(script), SavingArgs(), None, {}, {"actor": torch.nn.Linear(2, 1)},
                                    (39, 4, DIM))
    saver.save_agent(120)
    agent = torch.load(tmp_path / checkpoint.AGENT, weights_only=True)
    assert agent["script"] == ("sac_fudrl.py" if inside else str(tmp_path / "elsewhere" / "my_sac.py"))
    assert (agent["obs_dim"], agent["act_dim"], agent["emb_dim"], agent["global_step"]) == (39, 4, DIM, 120)


def test_the_memory_check_rounds_to_a_tenth_of_a_gigabyte(monkeypatch, capsys):
    """A buffer of 1,250,000,001 bytes on a machine of 1,050,000,001 bytes (pages of one byte): 1.250000001 GB reads
    1.3 and 1.050000001 GB reads 1.1, in gigabytes of 10^9 bytes (each just above a half tenth, so a divisor one byte
    larger would round both down)."""
    pages = {"SC_PHYS_PAGES": 1_050_000_001, "SC_PAGE_SIZE": 1}
    monkeypatch.setattr(checks.os, "sysconf", lambda name: pages[name])
    with pytest.raises(SystemExit):
        checks.check_fits_memory(1_250_000_001, "the replay buffer", cuda=False)
    assert capsys.readouterr().err.strip() == \
        "error: the replay buffer needs 1.3 GB, more than this machine's memory (1.1 GB)"


class Clock:
    """time.time() as the test sets it."""

    def __init__(self):
        self.now = 1000.0

    def __call__(self):
        return self.now


def test_the_speed_is_over_the_last_ten_intervals_by_default(monkeypatch):
    """Progress's window is the last 10 intervals between marks: one slow step (100 s) then 10 steps of 1 s each
    give 10 steps / 10 s = 1.0 step/s once the slow one has left the window (11 intervals would give 11 / 110 =
    0.1)."""
    clock = Clock()
    monkeypatch.setattr(records.time, "time", clock)
    progress = records.Progress(1000)
    clock.now += 100
    progress.mark(1)
    for step in range(2, 12):
        clock.now += 1
        speed = progress.mark(step)
    assert speed == pytest.approx(1.0)


def test_a_run_resumed_at_learning_starts_counts_its_speed_as_training_speed():
    """A mark at learning_starts itself opens the training window (Progress's docstring), so a run that starts (or
    resumes) exactly there is in training from its first line; one step earlier it is not."""
    assert records.Progress(1000, start_step=50, learning_starts=50).training_speed
    assert not records.Progress(1000, start_step=49, learning_starts=50).training_speed


def test_a_loaded_script_is_not_put_in_sys_modules_unless_asked(tmp_path):
    """load_script imports a file as a module of its own: by default it does not register it (a second load is a
    fresh module); register=True puts it in sys.modules under its name."""
    path = tmp_path / "fudrl_pinned_tiny_script.py"
    path.write_text("VALUE = 7\n")
    module = scripts.load_script(path)
    assert module.VALUE == 7 and "fudrl_pinned_tiny_script" not in sys.modules
    registered = scripts.load_script(path, name="fudrl_pinned_registered", register=True)
    try:
        assert sys.modules["fudrl_pinned_registered"] is registered
    finally:
        sys.modules.pop("fudrl_pinned_registered", None)


def test_loading_scripts_puts_the_repository_root_on_sys_path_once(tmp_path, monkeypatch):
    """The repository root goes first on sys.path when it is not there, and is not added again by later loads."""
    path = tmp_path / "fudrl_pinned_path_script.py"
    path.write_text("VALUE = 1\n")
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p != str(scripts.ROOT)])
    scripts.load_script(path)
    scripts.load_script(path)
    assert sys.path[0] == str(scripts.ROOT) and sys.path.count(str(scripts.ROOT)) == 1
