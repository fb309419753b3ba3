"""benchmark/launch.py --slurm against a real one-node Slurm cluster (Debian's slurm-wlm and munge), started in a
temporary folder: its own slurm.conf (through SLURM_CONF), spool, state and log folders and munge socket and key;
slurmctld, slurmd and munged are stopped at the end, also when a test fails.

    apt-get install -y slurm-wlm munge        # as root (.ci/run does it on a fresh machine)
    .venv/bin/python -m pytest -q tests/test_slurm_cluster.py

Scenarios, with --vlm random:tiny --render-quality fast and small budgets: (a) a Stage-1 array and a Stage-2 table
submitted right after it, held back by the dependency until the positives exist; (b) a run preempted by its time
limit writes its checkpoint, is requeued, resumes and ends with the episodes.csv of an uninterrupted run; (c)
scancel of a running task leaves it cancelled, not requeued; (d) --skip-done after everything finished submits
nothing.
"""
import csv
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DAEMONS = ("munged", "slurmctld", "slurmd")
CLIENTS = ("sbatch", "squeue", "scontrol", "scancel")
MISSING = [name for name in DAEMONS + CLIENTS if shutil.which(name) is None and not Path(f"/usr/sbin/{name}").exists()]
if MISSING:
    pytest.skip(f"needs Slurm and munge ({', '.join(MISSING)} not found): `apt-get install -y slurm-wlm munge` as "
                "root, then `.venv/bin/python -m pytest -q tests/test_slurm_cluster.py`", allow_module_level=True)
if os.geteuid() != 0:
    pytest.skip("the one-node Slurm cluster runs its daemons as root: run these tests as root",
                allow_module_level=True)

pytestmark = pytest.mark.slow


def daemon(name: str) -> str:
    return shutil.which(name) or f"/usr/sbin/{name}"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Cluster:
    """slurmctld + slurmd on localhost, one node of 2 CPUs, a munged of its own; everything under `root`."""

    def __init__(self, root: Path):
        self.root = root
        self.host = socket.gethostname().split(".")[0]
        self.env = {**os.environ, "SLURM_CONF": str(root / "slurm.conf")}
        for name in ("SLURM_JOB_ID", "SLURM_ARRAY_JOB_ID", "SLURM_ARRAY_TASK_ID"):  # not inside another job
            self.env.pop(name, None)
        self.pids = {}

    def write_config(self) -> None:
        r = self.root
        for d in ("state", "spool", "log", "munge"):
            (r / d).mkdir(mode=0o700)
        (r / "munge" / "munge.key").write_bytes(os.urandom(1024))
        (r / "munge" / "munge.key").chmod(0o400)
        (r / "plugstack.conf").write_text("")
        (r / "slurm.conf").write_text(f"""\
ClusterName=fudrltest
SlurmctldHost={self.host}(127.0.0.1)
SlurmctldPort={free_port()}
SlurmdPort={free_port()}
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket={r}/munge/munge.socket,cred_expire=10
StateSaveLocation={r}/state
SlurmdSpoolDir={r}/spool
SlurmctldPidFile={r}/slurmctld.pid
SlurmdPidFile={r}/slurmd.pid
SlurmctldLogFile={r}/log/slurmctld.log
SlurmdLogFile={r}/log/slurmd.log
PlugStackConfig={r}/plugstack.conf
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SchedulerType=sched/backfill
SchedulerParameters=sched_interval=5
JobCompType=jobcomp/none
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
MpiDefault=none
ReturnToService=2
MinJobAge=3600
KillWait=30
InactiveLimit=0
JobRequeue=1
NodeName={self.host} NodeAddr=127.0.0.1 CPUs=2 RealMemory=4000 State=UNKNOWN
PartitionName=debug Nodes={self.host} Default=YES MaxTime=INFINITE State=UP
""")

    def start(self) -> None:
        self.write_config()
        m = self.root / "munge"
        self.spawn("munged", [daemon("munged"), "--foreground", "--force", f"--socket={m}/munge.socket",
                              f"--key-file={m}/munge.key", f"--log-file={m}/munged.log", f"--pid-file={m}/munged.pid",
                              f"--seed-file={m}/munged.seed"])
        self.wait_for(lambda: (m / "munge.socket").exists(), "munged's socket")
        self.spawn("slurmctld", [daemon("slurmctld"), "-D", "-i"])
        self.spawn("slurmd", [daemon("slurmd"), "-D"])
        self.wait_for(lambda: self.node_state().startswith("IDLE"), "the node to be idle")

    def spawn(self, name: str, argv: list) -> None:
        log = open(self.root / "log" / f"{name}.console", "w")
        proc = subprocess.Popen(argv, env=self.env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        self.pids[name] = proc

    def wait_for(self, ready, what: str, timeout: float = 60) -> None:
        end = time.time() + timeout
        while time.time() < end:
            for name, proc in self.pids.items():
                if proc.poll() is not None:
                    raise RuntimeError(f"{name} exited ({proc.returncode}) while waiting for {what}: "
                                       f"{self.logs()}")
            if ready():
                return
            time.sleep(0.5)
        raise TimeoutError(f"no {what} in {timeout} s: {self.logs()}")

    def logs(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}" for p in sorted((self.root / "log").iterdir()))

    def run(self, *argv, check: bool = True) -> subprocess.CompletedProcess:
        return subprocess.run(list(argv), env=self.env, capture_output=True, text=True, check=check)

    def node_state(self) -> str:
        out = self.run("sinfo", "-h", "-N", "-o", "%T", check=False)
        return out.stdout.strip().upper()

    def own_processes(self) -> list:
        """Processes of this cluster's jobs (slurmstepd and what it runs): their environment names its slurm.conf."""
        mark = f"SLURM_CONF={self.env['SLURM_CONF']}".encode()
        daemons = {proc.pid for proc in self.pids.values()}
        found = []
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit() or int(entry.name) in daemons or int(entry.name) == os.getpid():
                continue
            try:
                if mark in (entry / "environ").read_bytes().split(b"\0"):
                    found.append(int(entry.name))
            except OSError:
                pass
        return found

    def stop(self) -> None:
        """Cancel every job, wait for its processes to end (KillWait), then stop the daemons; kill what is left."""
        if "slurmctld" in self.pids:
            self.run("scancel", "--full", "-u", "root", check=False)
            end = time.time() + 45
            while time.time() < end and (self.run("squeue", "-h", check=False).stdout.strip() or self.own_processes()):
                time.sleep(1)
        for name in ("slurmd", "slurmctld", "munged"):
            proc = self.pids.get(name)
            if proc is None or proc.poll() is not None:
                continue
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        for pid in self.own_processes():
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    c = Cluster(tmp_path_factory.mktemp("slurm"))
    try:
        c.start()
        yield c
    finally:
        c.stop()


# The submissions, all made at once when the first test starts, so that the cluster's 2 CPUs run them together.
VLM = "--vlm random:tiny --render-quality fast --no-cuda"
TRAIN = f"{VLM} --batch-size 32"
CHEAP = ("--gpus-per-task", "0", "--cpus", "1", "--mem", "400M", "--tasks", "door-open")
# sac_furl's steps: about 60 s on an idle 2-core machine. With --time 1 and --signal-lead 40 the SIGTERM comes 20-50 s
# into each start of the task (slurmctld looks at time limits every 30 s).
PREEMPTED_BUDGET = 1500


class Submitted:
    def __init__(self, cluster: Cluster, root: Path):
        self.cluster, self.root = cluster, root
        self.runs, self.ref, self.pos = root / "runs", root / "reference", root / "positives"
        self.jobs = {}

    def launch(self, name: str, *args, output_dir: Path = None) -> subprocess.Popen:
        argv = [sys.executable, str(ROOT / "benchmark" / "launch.py"), name, "--slurm", *CHEAP, "--output-dir",
                str(output_dir or self.runs), "--positives", str(self.pos), *map(str, args)]
        return subprocess.Popen(argv, env={**self.cluster.env, "OMP_NUM_THREADS": "1"}, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)

    def finish(self, name: str, proc: subprocess.Popen) -> str:
        out, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, f"{name}: {out}\n{err}"
        first = out.splitlines()[0]
        assert first.startswith("submitted job "), out
        self.jobs[name] = first.split()[2].rstrip(":")
        return out

    def submit_all(self) -> None:
        # the partition down while submitting (jobs queue, none starts), as on a busy cluster: Stage 1 is still
        # queued when the Stage-2 table is submitted, however slowly the launcher starts here
        self.cluster.run("scontrol", "update", "PartitionName=debug", "State=DOWN")
        # (b) seed 0 preempted by its 1-minute limit and the uninterrupted reference of seed 0; (c) seed 1 cancelled
        procs = {"preempt": self.launch("table1", "--seeds", 0, "--budget", PREEMPTED_BUDGET, "--time", 1,
                                        "--signal-lead", 40, "--extra", f"{TRAIN} --learning-starts 500"),
                 "reference": self.launch("table1", "--seeds", 0, "--budget", PREEMPTED_BUDGET, "--time", 10,
                                          "--extra", f"{TRAIN} --learning-starts 500", output_dir=self.ref),
                 "cancel": self.launch("table1", "--seeds", 1, "--budget", PREEMPTED_BUDGET, "--time", 10,
                                       "--extra", f"{TRAIN} --learning-starts 500"),
                 # (a) Stage 1: seed 0 from the scripted expert (1 episode), seed 1 from a FuRL run too short to
                 # succeed, so it writes no positives file
                 "expert": self.launch("stage1-expert", "--seeds", 0, "--num-positives", 1, "--extra", VLM),
                 "stage1": self.launch("stage1", "--seeds", 1, "--num-positives", 1, "--budget", 60,
                                       "--extra", f"{TRAIN} --learning-starts 50")}
        for name, proc in procs.items():
            self.finish(name, proc)
        # right after Stage 1, before its positives exist: the Stage-2 table waits for both Stage-1 jobs
        self.stage2_out = self.finish("stage2", self.launch(
            "table7", "--seeds", 0, 1, "--num-positives", 1, "--budget", 150,
            "--extra", f"{TRAIN} --learning-starts 100"))
        self.stage2_queued = self.cluster.run("squeue", "-h", "-j", self.jobs["stage2"], "-o", "%T|%r|%E").stdout
        self.cluster.run("scontrol", "update", "PartitionName=debug", "State=UP")

    def job(self, job_id: str) -> list:
        """scontrol's record of each task of a job array: [{"ArrayTaskId": ..., "JobState": ...}, ...]."""
        out = self.cluster.run("scontrol", "-o", "show", "job", job_id).stdout
        records = []
        for line in out.splitlines():
            fields = dict(word.split("=", 1) for word in line.split() if "=" in word)
            records.append(fields)
        task_id = lambda r: int(r["ArrayTaskId"]) if r.get("ArrayTaskId", "").isdigit() else -1  # noqa: E731
        return sorted(records, key=task_id)  # a pending array not yet split: -1 ("0-1")

    def wait(self, name: str, timeout: float = 900) -> list:
        """The tasks of a job, once none is pending or running (a requeued task is pending again)."""
        end = time.time() + timeout
        while time.time() < end:
            tasks = self.job(self.jobs[name])
            if tasks and all(t["JobState"] not in ("PENDING", "RUNNING", "REQUEUED", "COMPLETING", "CONFIGURING")
                             for t in tasks):
                return tasks
            time.sleep(2)
        raise TimeoutError(f"job {name} ({self.jobs[name]}) still running after {timeout} s: {self.job(self.jobs[name])}"
                           f"\n{self.cluster.logs()}")

    def log(self, name: str, task: int) -> str:
        experiment = {"preempt": "table1", "reference": "table1", "cancel": "table1", "expert": "stage1-expert",
                      "stage1": "stage1",
                      "stage2": "table7"}[name]
        root = self.ref if name == "reference" else self.runs
        return (root / "slurm" / f"fudrl-{experiment}_{self.jobs[name]}_{task}.out").read_text()


@pytest.fixture(scope="module")
def submitted(cluster, tmp_path_factory):
    s = Submitted(cluster, tmp_path_factory.mktemp("kit"))
    s.submit_all()
    return s


def run_folders(root: Path, key: str) -> list:
    return sorted(root.glob(f"{key}__*"))


def epoch(stamp: str) -> float:
    return time.mktime(time.strptime(stamp, "%Y-%m-%dT%H:%M:%S"))


def test_scancel_of_a_running_task_leaves_it_cancelled(submitted):
    s = submitted
    job = s.jobs["cancel"]
    end = time.time() + 900
    while not run_folders(s.runs, "door-open__furl_scratch_rho0.05__1"):  # running: its run has started
        assert time.time() < end, f"job {job} did not start its run: {s.job(job)}"
        time.sleep(0.5)
    time.sleep(2)
    s.cluster.run("scancel", job)
    time.sleep(20)  # longer than a requeued task waits before it may start again
    (record,) = s.job(job)
    assert (record["JobState"], record["Restarts"]) == ("CANCELLED", "0"), record
    assert "requeue " not in s.log("cancel", 0)


def without_wall_time(path: Path) -> list:
    with open(path) as f:
        rows = list(csv.DictReader(f))
    return [{k: v for k, v in row.items() if k != "wall_time"} for row in rows]


def test_preempted_run_is_requeued_and_resumes_to_the_uninterrupted_result(submitted):
    s = submitted
    task, key = f"{s.jobs['preempt']}_0", "door-open__furl_scratch_rho0.05__0"
    out = s.runs / "slurm" / f"fudrl-table1_{task}.out"
    end = time.time() + 900
    while "checkpoint written" not in (out.read_text() if out.exists() else ""):  # the first checkpointed stop
        assert time.time() < end, f"task {task} was not preempted: {s.job(s.jobs['preempt'])}\n{s.cluster.logs()}"
        time.sleep(1)
    # once is enough: a longer limit for the restarts, so that the test's time is bounded on a busy machine
    s.cluster.run("scontrol", "update", f"JobId={task}", "TimeLimit=10")
    (record,) = [t for t in s.wait("preempt") if t.get("ArrayTaskId") == "0"]
    log = s.log("preempt", 0)
    assert (record["JobState"], record["ExitCode"]) == ("COMPLETED", "0:0"), (record, log)
    assert int(record["Restarts"]) >= 1
    # the folder that finished is the one a SIGTERM stopped, resumed in place (a start stopped before its first
    # checkpoint leaves a folder without one, and the next start begins afresh)
    (folder,) = [d for d in run_folders(s.runs, key) if (d / "summary.json").is_file()]
    assert f"stopped by SIGTERM: checkpoint written; continue with --resume {folder}" in log
    assert f"requeue {task}: it resumes from its checkpoint when it starts again" in log
    assert f"resume: {key} from {folder} (restart " in log
    (reference,) = run_folders(s.ref, key)
    assert s.wait("reference")[0]["JobState"] == "COMPLETED"
    assert (reference / "summary.json").is_file()
    episodes = without_wall_time(folder / "episodes.csv")
    assert len(episodes) == PREEMPTED_BUDGET // 500
    assert episodes == without_wall_time(reference / "episodes.csv")


def test_stage2_waits_for_stage1_and_fails_in_one_line_where_it_came_short(submitted):
    s = submitted
    assert f"after job(s) {', '.join(sorted([s.jobs['expert'], s.jobs['stage1']]))}" in s.stage2_out.splitlines()[0]
    state, reason, dependency = s.stage2_queued.strip().split("|")
    assert state == "PENDING" and reason in ("Dependency", "PartitionDown"), s.stage2_queued
    assert f"afterany:{s.jobs['expert']}" in dependency and f"afterany:{s.jobs['stage1']}" in dependency
    stage1_ends = [epoch(t["EndTime"]) for name in ("expert", "stage1") for t in s.wait(name)]
    assert [t["JobState"] for name in ("expert", "stage1") for t in s.job(s.jobs[name])] == ["COMPLETED"] * 2
    assert (s.pos / "door-open__0.npz").is_file() and not (s.pos / "door-open__1.npz").exists()
    assert "Stage 1 came short: 0 of the 1 successful episodes" in s.log("stage1", 0)

    tasks = s.wait("stage2")
    assert all(epoch(t["StartTime"]) >= max(stage1_ends) for t in tasks)  # held back until Stage 1 ended
    assert [(t["JobState"], t["ExitCode"]) for t in tasks] == [("COMPLETED", "0:0"), ("FAILED", "1:0")]
    (done,) = run_folders(s.runs, "door-open__fudrl_dironly_rho0.05_lam30__0")
    assert (done / "summary.json").is_file()
    assert s.log("stage2", 1) == (
        f"error: {s.pos}/door-open__1.npz is missing: Stage 1 of door-open seed 1 (job "
        f"{', '.join(sorted([s.jobs['expert'], s.jobs['stage1']]))}) came short of 1 positive episodes or failed; "
        "nothing is trained without them\n")
    assert run_folders(s.runs, "door-open__fudrl_dironly_rho0.05_lam30__1") == []


def test_skip_done_after_everything_finished_submits_nothing(submitted):
    s = submitted
    for name in s.jobs:
        s.wait(name)
    before = s.cluster.run("squeue", "-h", "-t", "all", "-o", "%A").stdout.split()
    for name, args in (("stage1-expert", ("--seeds", 0, "--num-positives", 1, "--extra", VLM)),
                       ("table1", ("--seeds", 0, "--budget", PREEMPTED_BUDGET, "--extra", TRAIN)),
                       ("table7", ("--seeds", 0, "--num-positives", 1, "--budget", 150, "--extra", TRAIN))):
        out, err = s.launch(name, "--skip-done", *args).communicate(timeout=600)
        assert out == "" and err.splitlines()[-1] == "nothing to run: every run is done", err
        assert err.splitlines()[0].startswith("skip (done): door-open ")
    assert s.cluster.run("squeue", "-h", "-t", "all", "-o", "%A").stdout.split() == before
