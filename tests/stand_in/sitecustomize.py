"""The stand-in renderer in the tests' fresh interpreters that run many frames but test something else: the Slurm
scenario's jobs (tests/slurm_cluster.py) and the device check's dry run (tests/conftest.py). Python imports this
module at start-up from PYTHONPATH; with FUDRL_TESTS_STAND_IN_RENDERER set, FrameRenderer's mujoco.Renderer is
tests/script_process.StandInRenderer, as in the session's forked runs. Nothing else puts this folder on PYTHONPATH."""
import os

if os.environ.get("FUDRL_TESTS_STAND_IN_RENDERER"):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/, for script_process
    try:
        import script_process
    finally:
        sys.path.pop(0)
    script_process.install_stand_in_renderer()
