"""Drift guards: the copies between the scripts stay identical where the design says they are.

CleanRL pays for one-file scripts with duplication; these tests make the copies fail loudly when they drift.
"""
import ast
import difflib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAIN_SCRIPTS = ["sac_baseline.py", "sac_furl.py", "sac_fudrl.py"]
ABLATIONS = sorted((ROOT / "ablations").glob("*.py"))
MARK = "# ABLATION"

# Top-level definitions every script shares: task texts, env, renderer, SAC and its init, the replay buffer.
SHARED_BY_ALL = [
    "TASK_TEXTS", "Task", "MAX_EPISODE_STEPS", "make_env", "FrameRenderer", "dense_init_", "Actor", "TwinQ", "SAC",
    "ReplayBuffer",
]  # fmt: skip
# What sac_furl.py and sac_fudrl.py share: image pipeline, VLM encode, goal image, positional stream, rings, relay.
SHARED_BY_VLM_SCRIPTS = SHARED_BY_ALL + [
    "image_pipeline", "goal_frame", "VLM", "load_vlm", "Head", "RewardHeads", "positional_loss_stage1",
    "positional_loss_stage2", "RankingBuffer", "episode_positive_end", "RELAY_FREQS", "relay_acts",
]  # fmt: skip
# Where sac_fudrl.py is allowed to differ from sac_furl.py: the directional stream and its bookkeeping.
DIRECTIONAL = {
    "Args", "ARG_RANGES", "check_args", "directional_input", "directional_loss_negative", "directional_loss_positive",
    "head_losses", "shaped_reward", "EmbeddingReplayBuffer", "ranking_buffers", "EpisodeFrames", "store_frame",
    "add_episode_to_ranking_buffers", "EPISODE_FIELDS", "reset_episode", "preload_episodes", "log_episode", "main",
}  # fmt: skip
# The one line pair where the baseline's arguments differ: the authors' SAC baseline keeps a 1,000,000 replay buffer.
BASELINE_BUFFER = ("    buffer_size: int = 1_000_000", "    buffer_size: int = 500_000")


def definitions(path: Path) -> dict:
    """Source of every top-level function, class and assignment, by name."""
    src = path.read_text()
    out = {}
    for node in ast.parse(src).body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            out[node.name] = ast.get_source_segment(src, node)
        elif isinstance(node, ast.Assign):
            for target in node.targets:
                for name in ast.walk(target):
                    if isinstance(name, ast.Name):
                        out[name.id] = ast.get_source_segment(src, node)
    return out


@pytest.mark.parametrize("script", ["sac_furl.py", "sac_fudrl.py"])
def test_shared_with_baseline(script):
    base, other = definitions(ROOT / "sac_baseline.py"), definitions(ROOT / script)
    drifted = [name for name in SHARED_BY_ALL if base.get(name) != other.get(name)]
    assert not drifted, f"{script} drifted from sac_baseline.py in {drifted}"


def test_fudrl_shares_furl_code():
    furl, fudrl = definitions(ROOT / "sac_furl.py"), definitions(ROOT / "sac_fudrl.py")
    drifted = [name for name in SHARED_BY_VLM_SCRIPTS if furl.get(name) != fudrl.get(name)]
    assert not drifted, f"sac_fudrl.py drifted from sac_furl.py in {drifted}"
    # every other difference is part of the directional stream
    changed = {n for n in set(furl) | set(fudrl) if furl.get(n) != fudrl.get(n)}
    assert changed <= DIRECTIONAL, f"sac_fudrl.py differs from sac_furl.py outside the directional stream: {changed - DIRECTIONAL}"


def test_baseline_args_are_shared():
    """The baseline's fields (SAC and run settings) appear verbatim in the VLM scripts' Args, but for the buffer."""
    base = definitions(ROOT / "sac_baseline.py")["Args"].splitlines()
    for script in ("sac_furl.py", "sac_fudrl.py"):
        other = definitions(ROOT / script)["Args"].splitlines()[: len(base)]
        differ = [(a, b) for a, b in zip(base, other) if a != b]
        assert len(other) == len(base) and len(differ) == 2, f"{script}'s Args do not start with sac_baseline.py's fields"
        (buffer, buffer_vlm), (doc, doc_vlm) = differ
        assert (buffer, buffer_vlm) == BASELINE_BUFFER and "replay memory buffer size" in doc and "replay" in doc_vlm


def test_furl_args_are_kept_by_fudrl():
    furl = definitions(ROOT / "sac_furl.py")["Args"].splitlines()
    fudrl = definitions(ROOT / "sac_fudrl.py")["Args"].splitlines()
    sm = difflib.SequenceMatcher(a=furl, b=fudrl, autojunk=False)
    removed = [furl[i] for tag, i1, i2, _, _ in sm.get_opcodes() if tag in ("delete", "replace") for i in range(i1, i2)]
    # only rho's help text changes, to show lam in the shaped reward
    assert all("rho" in line or "weight of the VLM reward" in line for line in removed), removed


def test_there_are_three_ablations():
    assert [p.name for p in ABLATIONS] == [
        "sac_fudrl_dir_only.py",
        "sac_fudrl_generic_baseline.py",
        "sac_fudrl_no_positional.py",
    ]


@pytest.mark.parametrize("path", ABLATIONS, ids=lambda p: p.name)
def test_ablation_differs_only_in_marked_lines(path):
    parent = (ROOT / "sac_fudrl.py").read_text().splitlines()
    copy = path.read_text().splitlines()
    ops = difflib.SequenceMatcher(a=parent, b=copy, autojunk=False).get_opcodes()
    changes = [(tag, parent[i1:i2], copy[j1:j2]) for tag, i1, i2, j1, j2 in ops if tag != "equal"]
    assert changes, f"{path.name} is identical to sac_fudrl.py"
    for tag, old, new in changes:
        assert tag != "delete", f"{path.name} deletes lines of sac_fudrl.py without a marked replacement: {old}"
        unmarked = [line for line in new if MARK not in line]
        assert not unmarked, f"{path.name} has unmarked changed lines: {unmarked}"
    changed_lines = sum(len(new) for _, _, new in changes)
    assert changed_lines <= 10, f"{path.name} changes {changed_lines} lines: an ablation should be a handful"


def test_ablation_marks_match_the_paper():
    """Each ablation changes what its table says, and nothing else."""
    def added(name):
        parent = (ROOT / "sac_fudrl.py").read_text().splitlines()
        copy = (ROOT / "ablations" / name).read_text().splitlines()
        return [line for line in difflib.ndiff(parent, copy) if line.startswith("+ ") and not line.startswith("+ #")]

    generic = added("sac_fudrl_generic_baseline.py")
    assert len(generic) == 1 and '"robot arm beside table"' in generic[0]
    no_pos = added("sac_fudrl_no_positional.py")
    assert any("return r_task + rho * (lam * r_D)" in line for line in no_pos)
    assert any('"robot arm beside table"' in line for line in no_pos)  # Table V uses the generic l_b
    dir_only = added("sac_fudrl_dir_only.py")
    assert any("return F.normalize(delta, dim=-1)" in line for line in dir_only)
    assert any("RewardHeads(vlm.dim, vlm.dim)" in line for line in dir_only)
    assert any("lam: float = 30.0" in line for line in dir_only)


def test_ablations_find_the_shared_package():
    """`python ablations/X.py` puts ablations/ on sys.path: a link there makes `fudrl_utils` importable, unchanged."""
    link = ROOT / "ablations" / "fudrl_utils"
    assert link.is_symlink() and link.resolve() == (ROOT / "fudrl_utils").resolve()


@pytest.mark.parametrize("script", MAIN_SCRIPTS + [f"ablations/{p.name}" for p in ABLATIONS])
def test_scripts_import_the_plumbing_in_one_line(script):
    """Plumbing is imported, not copied: one `from fudrl_utils import ...` line, and none of its definitions."""
    src = (ROOT / script).read_text()
    imports = [line for line in src.splitlines() if line.startswith(("from fudrl_utils", "import fudrl_utils"))]
    assert len(imports) == 1, imports
    copied = {"fail", "clip_state_dict", "download_liv", "load_positives", "EpisodeLog", "write_summary", "git_commit"}
    assert not copied & set(definitions(ROOT / script)), copied & set(definitions(ROOT / script))
