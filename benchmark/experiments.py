"""The experiments of the paper's Section V as data: for each table, the script, exp name and flags of every row.

`benchmark/launch.py EXPERIMENT` runs each row once per task and seed (the paper's six tasks, seeds 0-3, 500k
steps). Stage 1 saves the positive episodes of each task and seed to POSITIVES/{task}__{seed}.npz; the Stage-2
protocol of Tables II-VII preloads the file of the same task and seed. Columns shared between tables are one
setting run once: Table IV's task-specific column and Table VII's concatenated one are table3's
fudrl_rho0.05_lam80; Table V's "with r_P" column and Table VI's (0.05, 80) are table4's fudrl_generic_rho0.05_lam80
(table6 lists it too), and Table III's FuRL at rho 1.0 is table2's furl_rho1.0 (table3 lists it too). A shared run
is run once: the launcher leaves out a run that a Slurm job of yours has queued or running, and --skip-done one
that has finished. A Stage-1 run that comes short of its positives keeps its checkpoint.pt, so that it can be
continued with a larger budget (`benchmark/launch.py positives` prints the command).
"""
from dataclasses import dataclass
from typing import Optional

PAPER_TASKS = ("drawer-open", "door-open", "window-open", "window-close", "push", "button-press-topdown")
PAPER_SEEDS = (0, 1, 2, 3)
PAPER_BUDGET = 500_000
PAPER_POSITIVES = 50  # positive episodes per task and seed: Stage 1 stops after 50, Tables II-VII preload 50

FURL, FUDRL, SAC = "sac_furl.py", "sac_fudrl.py", "sac_baseline.py"
GENERIC, NO_POSITIONAL, DIR_ONLY = (f"ablations/sac_fudrl_{name}.py"
                                    for name in ("generic_baseline", "no_positional", "dir_only"))


@dataclass(frozen=True)
class Row:
    script: str
    exp_name: str
    flags: tuple = ()


@dataclass(frozen=True)
class Experiment:
    about: str
    rows: tuple
    # Stage 1: the flags that name the positives file a run writes and how many episodes it saves;
    # None: it writes none
    saves: Optional[tuple] = None
    preloads: bool = False  # the Stage-2 protocol: --preload-positives POSITIVES/{task}__{seed}.npz --num-preload N


STAGE1_SAVES = ("--save-positives", "--stop-after-successes")


def furl(rho: str, exp_name: str = "") -> Row:
    return Row(FURL, exp_name or f"furl_rho{rho}", ("--rho", rho))


def fudrl(script: str, prefix: str, rho: str, lam: str) -> Row:
    return Row(script, f"{prefix}_rho{rho}_lam{lam}", ("--rho", rho, "--lam", lam))


EXPERIMENTS = {
    "stage1": Experiment("Stage 1 of the Stage-2 protocol (Sec. V-D): FuRL at rho 0.05 from scratch, stopped after "
                         "50 successful episodes, which it saves for Tables II-VII",
                         (furl("0.05", "furl_stage1_rho0.05"),), saves=STAGE1_SAVES),
    "stage1-expert": Experiment("positives from MetaWorld's scripted expert (tools/expert_positives.py) instead of "
                                "Stage 1: a quick way to try the Stage-2 tables, not the paper's protocol",
                                (Row("tools/expert_positives.py", "expert"),), saves=("--out", "--episodes")),
    "table1": Experiment("Table I and Fig. 3: time to first success of FuRL at rho 0.05 from scratch",
                         (furl("0.05", "furl_scratch_rho0.05"),)),
    "table2": Experiment("Table II: FuRL (positional reward only) rho sweep",
                         tuple(furl(rho) for rho in ("0.05", "0.25", "1.0", "2.0", "4.0")), preloads=True),
    "table3": Experiment("Table III and Figs. 4, 6: FuD-RL lambda sweep at rho 0.05 against SAC and FuRL at rho 1.0 "
                         "(Fig. 4's other FuRL lines are table2's)",
                         (Row(SAC, "sac"), furl("1.0"),
                          *(fudrl(FUDRL, "fudrl", "0.05", lam) for lam in ("30", "80", "150"))), preloads=True),
    "table4": Experiment("Table IV: FuD-RL with the generic baseline text 'robot arm beside table' (the "
                         "task-specific column is table3's fudrl_rho0.05_lam80)",
                         (fudrl(GENERIC, "fudrl_generic", "0.05", "80"),), preloads=True),
    "table5": Experiment("Table V: FuD-RL without the positional term r_P, generic l_b (the 'with r_P' column is "
                         "table4's)", (fudrl(NO_POSITIONAL, "fudrl_nopos", "0.05", "80"),), preloads=True),
    "table6": Experiment("Table VI: more positional weight at rho * lambda = 4, generic l_b ((0.05, 80) is table4's "
                         "setting)", tuple(fudrl(GENERIC, "fudrl_generic", rho, lam)
                                           for rho, lam in (("0.05", "80"), ("1.0", "4"), ("2.0", "2"))),
                         preloads=True),
    "table7": Experiment("Table VII: directional heads fed the change only, without s_t (the concatenated column is "
                         "table3's fudrl_rho0.05_lam80)", (fudrl(DIR_ONLY, "fudrl_dironly", "0.05", "30"),),
                         preloads=True),
}
