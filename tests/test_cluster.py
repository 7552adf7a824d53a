"""The grid on a real Ray cluster: two nodes on loopback addresses, token authentication on.

Runs only where Ray is installed (``pip install -r requirements-cluster.txt``, CI's cluster
stage). The head listens on 127.0.0.2 and the second node on 127.0.0.3: given 127.0.0.1, Ray
swaps in the machine's interface address, and this test sends traffic to loopback addresses
only. Each node offers one CPU, so the two runs go one to a node. Every Ray process reads the
test's random token (``RAY_AUTH_TOKEN_PATH``) and keeps its files in a temporary folder
(``RAY_TMPDIR``); the test stops exactly the processes of its own cluster, by their ids, even
when it fails (``ray stop`` would stop every Ray process on the machine).
"""

import fcntl
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import pytest

pytest.importorskip("ray")
psutil = pytest.importorskip("psutil")

from hevbook import experiments  # noqa: E402
from hevbook.data.format import MANIFEST_NAME  # noqa: E402
from hevbook.experiments.storage import dataset_dir, run_log_path  # noqa: E402

HEAD, WORKER = "127.0.0.2", "127.0.0.3"
RAY = os.path.join(os.path.dirname(sys.executable), "ray")
#: the two ci runs: Push Block's and Dungeon Escape's closed loops (each trains a team and a model)
ONLY = "loop/[pd]u*[ke]/seed0"
KILLED = "loop/push_block/seed0"


class LoopbackCluster:
    """A head and a worker node started with ``ray start``, and the environment that reaches
    them."""

    def __init__(self):
        self.root = tempfile.mkdtemp(prefix="hevray-")  # short: Ray's socket paths are long
        self.token_path = os.path.join(self.root, "token")
        with open(self.token_path, "w") as f:
            f.write(secrets.token_hex(32))
        os.chmod(self.token_path, 0o600)
        self.env = dict(os.environ, RAY_AUTH_MODE="token", RAY_AUTH_TOKEN_PATH=self.token_path,
                        RAY_TMPDIR=self.root, RAY_USAGE_STATS_ENABLED="0", OMP_NUM_THREADS="1")
        self.groups = []  # process groups of the `ray start` commands
        self.address = None

    def _start(self, *args):
        proc = subprocess.Popen([RAY, "start", *args, "--num-cpus", "1", "--num-gpus", "0",
                                 "--object-store-memory", str(100 * 2 ** 20),
                                 "--disable-usage-stats"], env=self.env,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                start_new_session=True)
        self.groups.append(proc.pid)
        out, _ = proc.communicate(timeout=180)
        assert proc.returncode == 0, out

    def start(self):
        self._start("--head", "--node-ip-address", HEAD, "--port", "0",
                    "--include-dashboard", "false")
        with open(os.path.join(self.root, "ray", "ray_current_cluster")) as f:
            self.address = f.read().strip()
        assert self.address.startswith(HEAD + ":"), self.address
        self._start("--address", self.address, "--node-ip-address", WORKER)

    def processes(self):
        """This cluster's processes: those of its `ray start` process groups, those whose
        environment names its RAY_TMPDIR, and their descendants."""
        found = {}
        for proc in psutil.process_iter():
            try:
                if proc.pid != os.getpid() and (
                        os.getpgid(proc.pid) in self.groups
                        or proc.environ().get("RAY_TMPDIR") == self.env["RAY_TMPDIR"]):
                    found[proc.pid] = proc
            except (psutil.Error, OSError):
                pass
        for proc in list(found.values()):
            try:
                found.update({p.pid: p for p in proc.children(recursive=True)})
            except psutil.Error:
                pass
        found.pop(os.getpid(), None)
        return list(found.values())

    def stop(self):
        procs = self.processes()
        for proc in procs:
            try:
                proc.terminate()
            except psutil.Error:
                pass
        _, alive = psutil.wait_procs(procs, timeout=5)
        for proc in alive:
            try:
                proc.kill()
            except psutil.Error:
                pass
        psutil.wait_procs(alive, timeout=10)
        shutil.rmtree(self.root, ignore_errors=True)


@pytest.fixture(scope="module")
def cluster():
    c = LoopbackCluster()
    try:
        c.start()
        yield c
    finally:
        c.stop()
        assert not [p for p in c.processes() if p.is_running()
                    and p.status() != psutil.STATUS_ZOMBIE], "the cluster did not stop"


_CONNECT = """
import json, sys, ray
try:
    ray.init(address=sys.argv[1], log_to_driver=False)
except Exception as err:
    print("REFUSED", type(err).__name__, err)
    sys.exit(3)
print(json.dumps(sorted(n["NodeManagerAddress"] for n in ray.nodes() if n["Alive"])))
"""


def _client(cluster, **env):
    env = {k: v for k, v in dict(cluster.env, **env).items() if v is not None}
    return subprocess.run([sys.executable, "-c", _CONNECT, cluster.address], env=env,
                          capture_output=True, text=True, timeout=120)


def test_the_cluster_has_two_loopback_nodes_and_refuses_a_client_without_its_token(cluster,
                                                                                   tmp_path):
    ok = _client(cluster)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert json.loads(ok.stdout.strip().splitlines()[-1]) == [HEAD, WORKER]
    # a client that sends no token, and one that sends another token: the cluster says no
    no_token = _client(cluster, RAY_AUTH_MODE="disabled", RAY_AUTH_TOKEN_PATH=None)
    wrong = tmp_path / "wrong-token"
    wrong.write_text(secrets.token_hex(32))
    wrong_token = _client(cluster, RAY_AUTH_TOKEN_PATH=str(wrong))
    for refused in (no_token, wrong_token):
        assert refused.returncode == 3, refused.stdout + refused.stderr
        assert "REFUSED AuthenticationError" in refused.stdout
        assert "Authentication token is missing or incorrect" in refused.stdout


def _headers(work, run):
    path = run_log_path(work, run)
    if not os.path.isfile(path):
        return []
    with open(path) as f:
        return [json.loads(line[len("# ray "):]) for line in f
                if line.startswith("# ray ") and line.endswith("\n")]  # whole lines only


def test_two_ci_runs_go_through_the_cluster_one_killed_and_resumed_from_its_checkpoint(
        cluster, tmp_path):
    work, results = str(tmp_path / "work"), str(tmp_path / "results")
    runs = experiments.grid("loop", "ci", ONLY)
    assert [r.id for r in runs] == [KILLED, "loop/dungeon_escape/seed0"]
    killed = runs[0]
    # hold the killed run's model lock (as a run training the same model would): its task
    # trains its team, records its scenes, then waits here, and is killed while it waits
    lock_path = os.path.join(work, killed.perception.id) + ".lock"
    os.makedirs(os.path.dirname(lock_path))
    lock = open(lock_path, "a")
    fcntl.flock(lock, fcntl.LOCK_EX)
    cmd = [sys.executable, "-m", "hevbook", "experiment", "loop", "--profile", "ci", "--only",
           ONLY, "--ray", cluster.address, "--work", work, "--results", results, "--no-progress"]
    t0 = time.perf_counter()
    driver = subprocess.Popen(cmd, env=cluster.env, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True)
    try:
        manifest = os.path.join(dataset_dir(work, killed.perception.dataset), MANIFEST_NAME)
        deadline = time.monotonic() + 400
        while time.monotonic() < deadline and driver.poll() is None:
            if os.path.isfile(manifest) and _headers(work, killed):
                with open(manifest) as f:
                    if json.load(f).get("complete"):
                        break
            time.sleep(0.2)
        assert driver.poll() is None, driver.communicate()[0]
        first = _headers(work, killed)
        assert len(first) == 1 and first[0]["found"]["team"] == {"agent_steps": 0}
        team_log = os.path.join(work, killed.team.id, "log.csv")
        with open(team_log) as f:
            trained = f.read()
        os.kill(first[0]["pid"], signal.SIGKILL)  # the worker process running the task
        fcntl.flock(lock, fcntl.LOCK_UN)
        out, _ = driver.communicate(timeout=600)
    finally:
        lock.close()
        if driver.poll() is None:  # the test failed while it waited: end its driver too
            driver.kill()
            driver.wait()
    seconds = time.perf_counter() - t0
    print(f"two ci loop runs through the cluster (one killed and resumed): {seconds:.1f} s")
    assert driver.returncode == 0, out
    assert "2 runs finished, 0 were done already, 0 failed, 1 submitted again" in out, out
    assert f"{KILLED}: WorkerCrashedError" in out, out

    for run in runs:  # the results landed here, written by the driver
        assert experiments.read_result(results, run) is not None, run.id
        assert experiments.read_result(results, run.team) is not None, run.team.id
    attempts = _headers(work, killed)
    assert [a["attempt"] for a in attempts] == [1, 2]
    # the second attempt found the team trained and the scenes recorded, and trained no further
    assert attempts[1]["found"]["team"] == {"agent_steps": killed.team.steps}
    assert attempts[1]["found"]["model"]["dataset"] is True
    with open(team_log) as f:
        assert f.read() == trained
    with open(experiments.storage.result_path(results, killed)) as f:
        result = json.load(f)
    assert result["team"]["retrained"] is False and result["retrain_seconds"] == 0
    assert set(result["variants"]) == {"ground_truth", "predicted", "blind"}
    # one CPU a node: the two runs started at once, one on each node
    nodes = {_headers(work, run)[0]["node"] for run in runs}
    assert nodes == {HEAD, WORKER}
