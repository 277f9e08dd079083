"""The Prefect flow over the DVC DAG: synthetic DAGs (retries, failures, parallelism, Dask) and the tiny pipeline."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from conftest import REPO, Phase, copy_repo

os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DVC_NO_ANALYTICS", "1")
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import pipelines.flow  # noqa: E402,F401  (Prefect sets up its log handlers now, on the real stderr, not a capsys one)
from pipelines.dag import DagError, data_fingerprint, load_dag, prune_lockfiles, select_stages  # noqa: E402
from pipelines.params import apply_params_set  # noqa: E402

# A synthetic stage: count its attempts, sleep, fail the first --fail-times attempts, else write out/NAME.txt.
STEP = '''\
import argparse, json, pathlib, sys, time
p = argparse.ArgumentParser()
p.add_argument("name")
p.add_argument("--sleep", type=float, default=0.0)
p.add_argument("--fail-times", type=int, default=0)
p.add_argument("--message", default="transient failure")
a = p.parse_args()
counter = pathlib.Path("attempts") / a.name
counter.parent.mkdir(exist_ok=True)
n = int(counter.read_text()) + 1 if counter.exists() else 1
counter.write_text(str(n))
start = time.time()
time.sleep(a.sleep)
if n <= a.fail_times:
    sys.exit(f"{a.name}: {a.message} (attempt {n})")
pathlib.Path("times").mkdir(exist_ok=True)
(pathlib.Path("times") / f"{a.name}.json").write_text(json.dumps([start, time.time()]))
pathlib.Path("out").mkdir(exist_ok=True)
(pathlib.Path("out") / f"{a.name}.txt").write_text(a.name)
'''

# flaky fails once; sleepy@a and sleepy@b are independent; after needs all three.
RETRY_DAG = '''\
stages:
  flaky:
    cmd: python step.py flaky --fail-times 1
    outs:
      - out/flaky.txt
  sleepy:
    foreach: [a, b]
    do:
      cmd: python step.py sleepy-${item} --sleep 2
      outs:
        - out/sleepy-${item}.txt
  after:
    cmd: python step.py after
    deps:
      - out/flaky.txt
      - out/sleepy-a.txt
      - out/sleepy-b.txt
    outs:
      - out/after.txt
'''

# two independent stages, then one that needs both
FAN_DAG = '''\
stages:
  sleepy:
    foreach: [a, b]
    do:
      cmd: python step.py sleepy-${item} --sleep 2
      outs:
        - out/sleepy-${item}.txt
  after:
    cmd: python step.py after
    deps:
      - out/sleepy-a.txt
      - out/sleepy-b.txt
    outs:
      - out/after.txt
'''

FAIL_DAG = '''\
stages:
  fine:
    cmd: python step.py fine
    outs:
      - out/fine.txt
  bad:
    cmd: python step.py bad --fail-times 99 --message "sensor calibration missing"
    outs:
      - out/bad.txt
  after_bad:
    cmd: python step.py after_bad
    deps:
      - out/bad.txt
    outs:
      - out/after_bad.txt
'''

# quick is first in dvc.yaml, but slow heads the longer chain (its meta.cost_s), so one worker starts slow first
PRIORITY_DAG = '''\
stages:
  quick:
    cmd: python step.py quick
    outs:
      - out/quick.txt
  slow:
    cmd: python step.py slow --sleep 0.5
    meta:
      cost_s: 600
    outs:
      - out/slow.txt
  after_slow:
    cmd: python step.py after_slow
    deps:
      - out/slow.txt
    outs:
      - out/after_slow.txt
'''

# fingerprint is always changed (like env_info) but writes the same file each time; after depends on it
ALWAYS_DAG = '''\
stages:
  fingerprint:
    cmd: python step.py fingerprint
    always_changed: true
    outs:
      - out/fingerprint.txt:
          cache: false
  after:
    cmd: python step.py after
    deps:
      - out/fingerprint.txt
    outs:
      - out/after.txt
'''

TINY_PLAY = {"episodes": 2, "steps_per_episode": 60}
TINY_SET = ["demos.episodes=2", "demos.skills=[open_drawer,turn_on_led]", "online.skills=[turn_on_led]"]


def _git_env() -> dict[str, str]:
    return dict(os.environ, GIT_AUTHOR_NAME="t", GIT_AUTHOR_EMAIL="t@t", GIT_COMMITTER_NAME="t",
                GIT_COMMITTER_EMAIL="t@t")


def make_repo(path: Path, dvc_yaml: str) -> Path:
    """A git + DVC repository with step.py and the given dvc.yaml."""
    from dvc.repo import Repo

    path.mkdir(parents=True)
    subprocess.run(["git", "init", "-q"], cwd=path, check=True)
    Repo.init(str(path)).close()
    (path / "step.py").write_text(STEP)
    (path / "dvc.yaml").write_text(dvc_yaml)
    return path


def attempts(repo: Path, name: str) -> int:
    """How many times the synthetic stage `name` started."""
    return int((repo / "attempts" / name).read_text())


def times(repo: Path, name: str) -> tuple[float, float]:
    """(start, end) wall clock of the synthetic stage's successful attempt."""
    start, end = json.loads((repo / "times" / f"{name}.json").read_text())
    return start, end


@pytest.fixture(scope="session")
def prefect_harness() -> Iterator[None]:
    """One temporary Prefect API for the whole session (its start-up is the slow part)."""
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        yield


@pytest.fixture(scope="session")
def mlflow_uri(tmp_path_factory: pytest.TempPathFactory) -> str:
    """One MLflow SQLite store for the synthetic flows (its first migration takes seconds)."""
    return f"sqlite:///{tmp_path_factory.mktemp('mlflow') / 'mlflow.db'}"


@pytest.fixture
def flow_env(monkeypatch: pytest.MonkeyPatch, mlflow_uri: str) -> None:
    """The flow process's environment: MLflow in the session store, this Python first on PATH."""
    monkeypatch.setenv("MLFLOW_TRACKING_URI", mlflow_uri)
    monkeypatch.setenv("PATH", os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")]))
    monkeypatch.delenv("DIWA_PIPELINE_RUN_ID", raising=False)


def killed_parent(script: str, env: dict[str, str] | None = None, timeout_s: float = 120) -> list[int]:
    """Run `script` (which prints pids on one line, then waits), SIGKILL it, and return the pids it printed."""
    env = dict(os.environ if env is None else env)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    proc = subprocess.Popen([sys.executable, "-c", script], env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            text=True)
    try:
        line = proc.stdout.readline() if proc.stdout else ""
        assert line.strip(), f"the parent printed no pids (exit code {proc.poll()})"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=timeout_s)  # not communicate(): children that outlive it may hold its stdout open
        for pipe in (proc.stdin, proc.stdout):
            if pipe:
                pipe.close()
    return [int(pid) for pid in line.split()]


def gone_within(pids: list[int], timeout_s: float) -> list[int]:
    """The pids still running (zombies count as gone) after waiting up to `timeout_s` for them to end."""
    from diwa.tracking import process_start

    deadline = time.monotonic() + timeout_s
    while (alive := [p for p in pids if process_start(p) is not None]) and time.monotonic() < deadline:
        time.sleep(0.1)
    for pid in alive:  # do not leak them into the rest of the session
        os.kill(pid, signal.SIGKILL)
    return alive


TIED_CHILDREN = '''
import subprocess, sys
from pipelines.lifeline import tie_to_this_process
single = subprocess.Popen(["sleep", "300"], stdout=subprocess.DEVNULL)
group = subprocess.Popen(["sh", "-c", "sleep 300 & echo $!; wait"], stdout=subprocess.PIPE, text=True,
                         start_new_session=True)
tie_to_this_process(single.pid, grace_s=2)
tie_to_this_process(group.pid, group=True, grace_s=2)
print(single.pid, group.pid, group.stdout.readline().strip(), flush=True)
sys.stdin.read()
'''

EPHEMERAL_SERVER = '''
import sys
from prefect.server.api.server import SubprocessASGIServer
from pipelines.lifeline import start_ephemeral_api
start_ephemeral_api()
print(SubprocessASGIServer().server_process.pid, flush=True)
sys.stdin.read()
'''


def flow_logs(flow_run_id: object) -> str:
    """Every log line of a flow run and its task runs, as stored by the Prefect API."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import LogFilter, LogFilterFlowRunId
    from prefect.logging.handlers import APILogWorker

    APILogWorker.drain_all(timeout=30)
    lines: list[str] = []
    with get_client(sync_client=True) as client:
        while True:
            page = client.read_logs(LogFilter(flow_run_id=LogFilterFlowRunId(any_=[flow_run_id])), limit=200,
                                    offset=len(lines))
            lines.extend(log.message for log in page)
            if len(page) < 200:
                return "\n".join(lines)


# ---------------------------------------------------------------- no Prefect needed


def test_dag_comes_from_dvc_with_foreach_expanded(tmp_path: Path) -> None:
    repo = make_repo(tmp_path / "r", RETRY_DAG)
    dag = load_dag(repo)
    assert [s.name for s in dag][-1] == "after"
    assert {s.name for s in dag} == {"flaky", "sleepy@a", "sleepy@b", "after"}
    after = dag[-1]
    assert after.upstream == ("flaky", "sleepy@a", "sleepy@b") and after.outs == ("out/after.txt",)
    assert [s.name for s in select_stages(dag, ["after"])] == [s.name for s in dag]  # upstream comes along
    assert [s.name for s in select_stages(dag, ["sleepy"])] == ["sleepy@a", "sleepy@b"]  # a foreach group
    with pytest.raises(DagError, match="unknown stage 'nope' \\(stages: flaky, sleepy@a"):
        select_stages(dag, ["nope"])


def test_a_second_pipeline_file_runs_only_when_named(tmp_path: Path) -> None:
    repo = make_repo(tmp_path / "r", RETRY_DAG)
    (repo / "extra").mkdir()
    (repo / "extra" / "dvc.yaml").write_text('''\
stages:
  later:
    wdir: ..
    cmd: python step.py later
    deps: [out/after.txt]
    outs: [out/later.txt]
''')
    dag = load_dag(repo)
    later = next(s for s in dag if s.name == "extra/dvc.yaml:later")
    assert later.dvcfile == "extra/dvc.yaml" and later.upstream == ("after",)  # across pipeline files
    assert "extra/dvc.yaml:later" not in {s.name for s in select_stages(dag, None)}  # the default: dvc.yaml's
    assert {s.name for s in select_stages(dag, None)} == {"flaky", "sleepy@a", "sleepy@b", "after"}
    for name in ("extra/dvc.yaml", "later", "extra/dvc.yaml:later"):  # the file, the bare name, the address
        assert [s.name for s in select_stages(dag, [name])][-1] == "extra/dvc.yaml:later"
        assert len(select_stages(dag, [name])) == 5  # with everything upstream


def test_only_changed_stages_and_their_downstream_need_dvc_repro() -> None:
    from pipelines.dag import DagStage
    from pipelines.flow import backoff, may_run
    from pipelines.stage import Outcome, outcome_of

    dag = [DagStage("a", "x"), DagStage("b", "x", upstream=("a",)), DagStage("c", "x"),
           DagStage("d", "x", upstream=("b", "c"))]
    assert may_run(dag, {"a"}) == {"a", "b", "d"}
    assert may_run(dag, {"c"}) == {"c", "d"}
    assert may_run(dag, set()) == set()
    assert may_run(dag, None) == {"a", "b", "c", "d"}  # DVC's lock was busy: let dvc repro decide each
    assert backoff(3, 5.0) == [5.0, 10.0, 20.0] and backoff(0, 5.0) == []
    assert outcome_of(["Stage 'a' didn't change, skipping"], "a") is Outcome.SKIPPED
    assert outcome_of(["Stage 'a' is cached - skipping run, checking out outputs"], "a") is Outcome.RESTORED
    assert outcome_of(["Running stage 'a':"], "a") is Outcome.RAN


def test_a_stage_process_reports_its_wall_cpu_and_memory_and_the_metric_names_are_mlflows(tmp_path: Path) -> None:
    from pipelines.runs import stage_cost_metrics
    from pipelines.stage import Outcome, run_stage_process

    repo = make_repo(tmp_path / "r", ALWAYS_DAG)
    lines: list[str] = []
    result = run_stage_process("fingerprint", repo, {}, lines.append)
    assert result.outcome is Outcome.RAN and any("Running stage 'fingerprint'" in line for line in lines)
    assert result.wall_s > 0.3 and 0.2 < result.cpu_s < 4 * result.wall_s  # DVC's process and the command's
    assert 20 < result.max_rss_mb < 4000
    assert result.as_dict()["outcome"] == "ran"
    metrics = stage_cost_metrics({"finetune@close_drawer": {"wall_s": 1.0}, "collect_play": {"cpu_s": 2.0}})
    assert metrics == {"stage/finetune.close_drawer/wall_s": 1.0, "stage/collect_play/cpu_s": 2.0}


def test_real_dag_has_every_collect_item_and_a_data_fingerprint() -> None:
    dag = {s.name: s for s in load_dag(REPO)}
    assert "collect_play" in dag and "collect_demos@open_drawer" in dag
    assert dag["collect_demos@open_drawer"].metrics == ("data/metrics/demos/open_drawer.json",)
    # matrix stages (skill x seed) are expanded with their upstream per item
    tuned = dag["finetune@open_drawer-0"]
    assert {"pretrain_policy@open_drawer-0", "train_classifier@open_drawer", "train_world_model"} <= set(tuned.upstream)
    assert tuned.outs[0] == "data/policy/open_drawer/seed0/finetuned.pt"
    assert "finetune@open_drawer-0" in dag["evaluate@open_drawer-0"].upstream
    assert [s.name for s in select_stages(list(dag.values()), ["evaluate@open_drawer-0"])][-1] == "evaluate@open_drawer-0"
    fp = data_fingerprint(REPO)
    assert "data/play.hdf5" in fp.parts and "data/demos/open_drawer.hdf5" in fp.parts
    assert len(fp.digest) == 16 and fp == data_fingerprint(REPO)


def test_dvc_reads_yaml_with_ruamels_c_loader() -> None:
    from ruamel.yaml import YAML

    assert YAML(typ="safe").Parser.__name__ == "CParser"  # pure Python reads the 175-stage dvc.lock 5x slower


def test_two_seeds_fan_every_policy_stage_out_per_seed_with_its_own_outputs(tmp_path: Path) -> None:
    import yaml

    repo = make_repo(tmp_path / "r", (REPO / "dvc.yaml").read_text())
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    params["seeds"] = [0, 1]
    (repo / "params.yaml").write_text(yaml.safe_dump(params))
    dag = {s.name: s for s in load_dag(repo)}
    for stage, out in (("pretrain_policy", "base.pt"), ("finetune", "finetuned.pt")):
        for seed in (0, 1):
            item = dag[f"{stage}@open_drawer-{seed}"]
            assert item.cmd == f"python -m stages.{stage} --skill open_drawer --seed {seed}"
            assert f"data/policy/open_drawer/seed{seed}/{out}" in item.outs
    assert "pretrain_policy@open_drawer-1" in dag["finetune@open_drawer-1"].upstream
    assert "finetune@open_drawer-0" not in dag["evaluate@open_drawer-1"].upstream  # each seed its own chain
    assert {f"evaluate@{s}-{n}" for s in params["demos"]["skills"] for n in (0, 1)} <= set(dag["report"].upstream)
    assert {"finetune_online@turn_on_led-1", "diagnose_imagination@turn_on_led-1"} <= set(dag)


# one stage per item of params.yaml's `items` (like the policy stages per seed)
ITEMS_DAG = '''\
stages:
  step:
    foreach: ${items}
    do:
      cmd: python step.py step-${item}
      deps:
        - step.py  # DVC's run-cache keeps only stages with a dependency
      outs:
        - out/step-${item}.txt
'''


def test_lock_entries_of_stages_no_longer_defined_are_dropped_and_come_back_from_the_run_cache(tmp_path: Path) -> None:
    import yaml

    repo = make_repo(tmp_path / "r", ITEMS_DAG)
    (repo / "params.yaml").write_text("items: [a, b]\n")
    subprocess.run([sys.executable, "-m", "dvc", "repro", "-q"], cwd=repo, check=True, env=_git_env())
    lock = repo / "dvc.lock"
    assert set(yaml.safe_load(lock.read_text())["stages"]) == {"step@a", "step@b"}
    (repo / "params.yaml").write_text("items: [a]\n")  # step@b is no longer defined: DVC keeps its entry
    assert prune_lockfiles(repo, load_dag(repo)) == {"dvc.lock": ["step@b"]}
    kept = yaml.safe_load(lock.read_text())
    assert set(kept["stages"]) == {"step@a"} and kept["schema"] == "2.0"
    before = lock.stat().st_mtime_ns
    assert prune_lockfiles(repo, load_dag(repo)) == {} and lock.stat().st_mtime_ns == before  # not rewritten
    (repo / "params.yaml").write_text("items: [a, b]\n")
    out = subprocess.run([sys.executable, "-m", "dvc", "repro"], cwd=repo, check=True, env=_git_env(),
                         capture_output=True, text=True).stdout
    assert "Stage 'step@b' is cached - skipping run" in out and attempts(repo, "step-b") == 1  # restored, not re-run
    assert set(yaml.safe_load(lock.read_text())["stages"]) == {"step@a", "step@b"}


def test_params_set_validates_then_edits_in_place_keeping_comments(tmp_path: Path) -> None:
    from diwa.config import load_params
    from diwa.errors import ConfigError

    params = tmp_path / "params.yaml"
    shutil.copy(REPO / "params.yaml", params)
    with pytest.raises(ConfigError, match="unknown key 'demos.episodez'"):
        apply_params_set(params, ["demos.episodez=3"])
    with pytest.raises(ConfigError, match="demos.episodes: must be >= 1"):
        apply_params_set(params, ["demos.episodes=0"])
    assert params.read_text() == (REPO / "params.yaml").read_text()  # rejected overrides change nothing
    apply_params_set(params, TINY_SET)
    loaded = load_params(params)
    assert loaded.demos.episodes == 2 and loaded.demos.skills == ["open_drawer", "turn_on_led"]
    text = params.read_text()
    assert "skills: &skills [open_drawer, turn_on_led]" in text and "# std of Gaussian noise on expert actions" in text
    before = (REPO / "params.yaml").read_text().splitlines()
    changed = [line for line in text.splitlines() if line not in before]  # every other line kept byte for byte
    assert [line.split("#")[0].strip() for line in changed] == [
        "skills: &skills [open_drawer, turn_on_led]", "episodes: 2", "skills: [turn_on_led]"]
    assert len(text.splitlines()) == len(before) - 1  # the two-line skills list is one line now
    import yaml

    block = tmp_path / "block.yaml"  # block-style lists behind an anchor (yaml.safe_dump's layout): re-dumped
    block.write_text(yaml.safe_dump(yaml.safe_load((REPO / "params.yaml").read_text()), sort_keys=False))
    apply_params_set(block, TINY_SET)
    loaded = load_params(block)
    assert loaded.demos.skills == ["open_drawer", "turn_on_led"] and loaded.online.skills == ["turn_on_led"]


def test_flow_cli_rejects_bad_input_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from pipelines.flow import main

    repo = make_repo(tmp_path / "r", RETRY_DAG)
    capsys.readouterr()  # dvc init's messages
    for args, message in ((["--stages", "nope"], "error: unknown stage 'nope'"),
                          (["--max-workers", "0"], "error: --max-workers: must be at least 1"),
                          (["--retries", "-1"], "error: --retries: must not be negative"),
                          (["--retry-delay", "-1"], "error: --retry-delay: must not be negative"),
                          (["--params-set", "seed=1"], f"error: {repo / 'params.yaml'}: file not found"),
                          (["--task-runner", "threads", "--dask-address", "tcp://127.0.0.1:1"],
                           "error: --dask-address needs --task-runner dask")):
        assert main(["--repo", str(repo), *args]) == 2
        err = capsys.readouterr().err
        assert err.startswith(message) and len(err.strip().splitlines()) == 1, err


def test_tied_children_and_process_groups_end_when_their_parent_is_killed() -> None:
    pids = killed_parent(TIED_CHILDREN)
    assert len(pids) == 3  # a child, and a process group's leader and its member
    assert gone_within(pids, timeout_s=10) == []


def _killed_flow_process(tmp_path: Path, phase: Phase) -> list[int]:
    """A flow process's temporary Prefect server, the flow process SIGKILLed, in the background while the other
    tests run: the server's pid if it was still running 15 s later."""
    env = {k: v for k, v in phase.environ.items() if k != "PREFECT_API_URL"}
    env.update(PREFECT_HOME=str(tmp_path / "prefect-home"), PREFECT_SERVER_ANALYTICS_ENABLED="false")
    (server,) = killed_parent(EPHEMERAL_SERVER, env)
    return gone_within([server], timeout_s=15)


@pytest.mark.slow
@pytest.mark.background.with_args(_killed_flow_process)
def test_the_flows_temporary_prefect_server_ends_when_the_flow_process_is_killed(background: Phase) -> None:
    assert background.result() == [], "the uvicorn server outlived the killed flow process"


# ---------------------------------------------------------------- flows under the Prefect test harness


@pytest.mark.slow
def test_flaky_stage_is_retried_independent_stages_overlap_then_noop(tmp_path: Path, prefect_harness: None,
                                                                     flow_env: None) -> None:
    from pipelines.flow import build_flow

    repo = make_repo(tmp_path / "r", RETRY_DAG)
    flow = build_flow("threads", max_workers=3)
    state = flow(repo=str(repo), retries=2, retry_delay_s=0.2, return_state=True)
    assert state.is_completed(), state.message
    assert state.result() == {"flaky": "ran", "sleepy@a": "ran", "sleepy@b": "ran", "after": "ran"}
    assert attempts(repo, "flaky") == 2  # failed once, retried, succeeded
    logs = flow_logs(state.state_details.flow_run_id)
    assert "flaky: transient failure (attempt 1)" in logs and "Running stage 'after'" in logs
    (a0, a1), (b0, b1) = times(repo, "sleepy-a"), times(repo, "sleepy-b")
    assert max(a0, b0) < min(a1, b1), "independent stages did not run in parallel"
    assert times(repo, "after")[0] >= max(a1, b1, times(repo, "flaky")[1])

    again = flow(repo=str(repo), retries=0, return_state=True)
    assert again.is_completed() and set(again.result().values()) == {"skipped"}
    assert "Stage 'after' didn't change, skipping" in flow_logs(again.state_details.flow_run_id)
    assert attempts(repo, "after") == 1


@pytest.mark.slow
def test_an_always_changed_stage_runs_first_and_spares_what_its_output_leaves_alone(
        tmp_path: Path, prefect_harness: None, flow_env: None) -> None:
    from pipelines.flow import build_flow

    repo = make_repo(tmp_path / "r", ALWAYS_DAG)
    flow = build_flow("threads", max_workers=2)
    first = flow(repo=str(repo), retries=0, return_state=True)
    assert first.is_completed() and first.result() == {"fingerprint": "ran", "after": "ran"}
    again = flow(repo=str(repo), retries=0, return_state=True)
    assert again.is_completed() and again.result() == {"fingerprint": "ran", "after": "skipped"}
    # the DVC check after the fingerprint ran saw `after` up to date: no `dvc repro` process for it
    assert "Stage 'after' didn't change, skipping (DVC's check at the start" in flow_logs(again.state_details.flow_run_id)
    assert attempts(repo, "fingerprint") == 2 and attempts(repo, "after") == 1


def test_uptodate_answers_without_prefect_rerunning_only_the_always_changed_stage(tmp_path: Path) -> None:
    from pipelines.uptodate import main as uptodate

    repo = make_repo(tmp_path / "r", ALWAYS_DAG)
    subprocess.run(["dvc", "repro", "-q"], cwd=repo, check=True, env=_git_env())
    assert uptodate(["--repo", str(repo)]) == 0  # fingerprint re-ran in place, wrote the same file
    assert attempts(repo, "fingerprint") == 2 and attempts(repo, "after") == 1
    (repo / "out" / "after.txt").write_text("edited")
    assert uptodate(["--repo", str(repo)]) == 1  # a stage DVC would run
    subprocess.run(["dvc", "repro", "-q"], cwd=repo, check=True, env=_git_env())
    (repo / "dvc.yaml").write_text(ALWAYS_DAG.replace("fingerprint.txt:\n          cache: false", "fingerprint.txt"))  # its output now cached
    subprocess.run(["dvc", "repro", "-q"], cwd=repo, check=True, env=_git_env())
    assert uptodate(["--repo", str(repo)]) == 1  # re-running it outside DVC would bypass the cache: cannot tell


def test_the_critical_path_counts_a_stage_and_its_longest_downstream_chain(tmp_path: Path) -> None:
    from pipelines.dag import DEFAULT_COST_S, critical_path_s

    dag = load_dag(make_repo(tmp_path / "r", PRIORITY_DAG))
    assert {s.name: s.cost_s for s in dag} == {"quick": DEFAULT_COST_S, "slow": 600.0, "after_slow": DEFAULT_COST_S}
    assert critical_path_s(dag) == {"quick": DEFAULT_COST_S, "slow": 600.0 + DEFAULT_COST_S,
                                    "after_slow": DEFAULT_COST_S}


@pytest.mark.slow
def test_one_worker_starts_the_longest_chain_first_and_waits_for_nothing(tmp_path: Path, prefect_harness: None,
                                                                         flow_env: None) -> None:
    from pipelines.flow import build_flow

    repo = make_repo(tmp_path / "r", PRIORITY_DAG)
    state = build_flow("threads", max_workers=1)(repo=str(repo), retries=0, return_state=True)
    assert state.is_completed(), state.message
    assert times(repo, "slow")[1] <= times(repo, "quick")[0]  # dvc.yaml's order would have run quick first
    assert times(repo, "slow")[1] <= times(repo, "after_slow")[0]


@pytest.mark.slow
def test_stage_that_keeps_failing_fails_the_flow_with_its_message(tmp_path: Path, prefect_harness: None,
                                                                   flow_env: None) -> None:
    from pipelines.flow import pipeline

    repo = make_repo(tmp_path / "r", FAIL_DAG)
    state = pipeline(repo=str(repo), retries=1, retry_delay_s=0.1, return_state=True)
    assert state.is_failed()
    assert "bad: sensor calibration missing (attempt 2)" in state.message
    assert attempts(repo, "bad") == 2  # one retry, then given up
    assert (repo / "out/fine.txt").exists() and not (repo / "out/after_bad.txt").exists()
    logs = flow_logs(state.state_details.flow_run_id)
    assert "bad: sensor calibration missing (attempt 1)" in logs
    assert "1 stage(s) failed: bad: stage 'bad' failed" in logs
    assert "after_bad                                not run" in logs


@pytest.mark.slow
def test_dask_task_runner_on_a_local_two_worker_cluster(tmp_path: Path, prefect_harness: None,
                                                        flow_env: None) -> None:
    from pipelines.flow import build_flow

    repo = make_repo(tmp_path / "r", FAN_DAG)
    state = build_flow("dask", max_workers=2)(repo=str(repo), retries=0, return_state=True)
    assert state.is_completed(), state.message
    assert state.result() == {"sleepy@a": "ran", "sleepy@b": "ran", "after": "ran"}
    (a0, a1), (b0, b1) = times(repo, "sleepy-a"), times(repo, "sleepy-b")
    assert max(a0, b0) < min(a1, b1), "the two Dask workers did not run the independent stages together"
    assert times(repo, "after")[0] >= max(a1, b1)
    logs = flow_logs(state.state_details.flow_run_id)
    assert "Running stage 'sleepy@a'" in logs and "Running stage 'after'" in logs


# ---------------------------------------------------------------- the tiny real pipeline


def tiny_repo(work: Path) -> Path:
    """A copy of this repository (a git repo of its own) at the tiny play scale, without dvc.lock."""
    import yaml

    work.mkdir()
    copy_repo(work)
    params = yaml.safe_load((work / "params.yaml").read_text())
    params["play"].update(TINY_PLAY)
    (work / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    (work / "dvc.lock").unlink(missing_ok=True)
    for cmd in (["git", "init", "-q"], ["git", "add", "-A"], ["git", "commit", "-qm", "tiny"]):
        subprocess.run(cmd, cwd=work, env=_git_env(), check=True, capture_output=True)
    return work


@pytest.mark.slow
def test_tiny_pipeline_flow_end_to_end_then_a_noop_run_with_prefect_start(
        tmp_path: Path, run_env: dict[str, str], prefect_harness: None, monkeypatch: pytest.MonkeyPatch) -> None:
    import mlflow

    from pipelines.flow import build_flow

    work = tiny_repo(tmp_path / "repo")
    for key in ("MLFLOW_TRACKING_URI", "PATH"):
        monkeypatch.setenv(key, run_env[key])
    monkeypatch.delenv("DIWA_PIPELINE_RUN_ID", raising=False)
    stages = ["collect_play", "collect_demos"]  # the data stages: later stages are tested by their own tests
    state = build_flow("threads", max_workers=3)(repo=str(work), stages=stages, params_set=TINY_SET, retries=0,
                                                 return_state=True)
    assert state.is_completed(), state.message
    assert state.result() == {"env_info": "ran", "collect_play": "ran", "collect_demos@open_drawer": "ran",
                              "collect_demos@turn_on_led": "ran"}  # env_info: always run, first (the env's fingerprint)
    import yaml

    demos = yaml.safe_load((work / "params.yaml").read_text())["demos"]  # --params-set stays in params.yaml
    assert demos["episodes"] == 2 and demos["skills"] == ["open_drawer", "turn_on_led"]
    for skill in ("open_drawer", "turn_on_led"):
        assert json.loads((work / f"data/metrics/demos/{skill}.json").read_text())["episodes"] == 2
    assert json.loads((work / "data/metrics/play.json").read_text())["frames"] == 120

    client = mlflow.MlflowClient(tracking_uri=run_env["MLFLOW_TRACKING_URI"])
    runs = client.search_runs([client.get_experiment_by_name("diwa").experiment_id])
    parent = next(r for r in runs if r.info.run_name == "pipeline")
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
    assert sorted(r.info.run_name for r in children) == ["collect_demos@open_drawer", "collect_demos@turn_on_led",
                                                         "collect_play"]
    pid = parent.data.tags["diwa.pipeline_run_id"]
    assert {r.data.tags["diwa.pipeline_run_id"] for r in children} == {pid}
    assert parent.data.metrics["pipeline/stages_ran"] == 4 and parent.data.params["demos.episodes"] == "2"  # with env_info
    assert "collect_demos:open_drawer/expert_success_rate" in parent.data.metrics

    # A no-op run from the command line, with a fresh Prefect home: the ephemeral API starts from scratch.
    env = {k: v for k, v in run_env.items() if k != "PREFECT_API_URL"}
    env["PREFECT_HOME"] = str(tmp_path / "prefect-home")
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pipelines.flow", "--stages", *stages], cwd=work, env=env,
                          capture_output=True, text=True, timeout=300)
    wall = time.perf_counter() - start
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = [line for line in proc.stdout.splitlines() if line.startswith("collect_")]
    assert summary == ["collect_play: skipped", "collect_demos@open_drawer: skipped",
                       "collect_demos@turn_on_led: skipped"], proc.stdout
    print(f"\nno-op flow run, Prefect start included: {wall:.1f} s")  # printed, not asserted: a busy machine
    # took 64.5 s where a quiet one takes ~20 s (docs/orchestration.md measures it)
