"""`diwa rollout`: cameras side by side, GIF and MP4 files, the episodes' video, its errors, and the command itself
on a tiny untrained world model and policy (from a file and from the MLflow registry)."""
from __future__ import annotations

import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import REPO
from diwa.cli import main
from diwa.config import PolicyConfig, WorldModelConfig
from diwa.envs import get_env_spec
from diwa.envs.playtable import PlayTableEnv
from diwa.evaluation import EvalResult
from diwa.evaluation.rollout import render_views
from diwa.evaluation.video import (VideoError, check_video_path, ffmpeg_executable, side_by_side, upscale,
                                   write_video)
from diwa.evaluation.watch import (FAILURE_RGB, SUCCESS_RGB, RolloutError, check_cameras, episodes_video,
                                   parse_model_ref)
from diwa.policy import build_policy, policy_checkpoint
from diwa.world_model.train import build_world_model, model_checkpoint

SKILL = "turn_on_led"
OBS = {"proprio": (8,), "scene": (6,)}


def _solid(colours: list[tuple[int, int, int]], h: int = 12, w: int = 20) -> np.ndarray:
    """One frame of each colour, (len(colours), h, w, 3) uint8."""
    return np.stack([np.full((h, w, 3), c, np.uint8) for c in colours])


def _gif(path: Path) -> tuple[list[np.ndarray], list[int], tuple[int, int]]:
    """A GIF's frames as RGB arrays, their durations in ms, and its (width, height)."""
    from PIL import Image

    with Image.open(path) as im:
        frames, durations = [], []
        for i in range(im.n_frames):
            im.seek(i)
            frames.append(np.asarray(im.convert("RGB")))
            durations.append(im.info["duration"])
        return frames, durations, im.size


# ---------------------------------------------------------------- composition and files


def test_side_by_side_keeps_each_view_in_its_place() -> None:
    left, right = _solid([(10, 20, 30)] * 3, 4, 5), _solid([(200, 100, 0)] * 3, 4, 5)  # (T=3, H=4, W=5, 3)
    both = side_by_side([left, right])
    assert both.shape == (3, 4, 10, 3) and both.dtype == np.uint8
    np.testing.assert_array_equal(both[:, :, :5], left)
    np.testing.assert_array_equal(both[:, :, 5:], right)
    assert side_by_side([left[0], right[0], left[0]]).shape == (4, 15, 3)  # one frame, three views
    with pytest.raises(ValueError, match="share one shape"):
        side_by_side([left, right[:, :3]])
    with pytest.raises(ValueError, match="at least one view"):
        side_by_side([])
    big = upscale(left[:1], 3)
    assert big.shape == (1, 12, 15, 3) and (big == left[0, 0, 0]).all()


def test_render_views_left_half_is_the_first_camera() -> None:
    env = PlayTableEnv(obs_keys=("proprio",), image_size=32, skill=SKILL)
    env.reset(seed=0, options={"skill": SKILL})
    static, gripper = env.render_camera("static_cam"), env.render_camera("gripper_cam")  # (32, 32, 3) each
    assert not np.array_equal(static, gripper)
    frame = render_views(env, ["static_cam", "gripper_cam"])
    assert frame.shape == (32, 64, 3)
    np.testing.assert_array_equal(frame[:, :32], static)
    np.testing.assert_array_equal(frame[:, 32:], gripper)
    np.testing.assert_array_equal(render_views(env, ["gripper_cam", "static_cam"])[:, :32], gripper)
    np.testing.assert_array_equal(render_views(env, "static_cam"), static)  # one camera: as before
    cameras = get_env_spec("playtable").cameras
    check_cameras(cameras, ["gripper_cam"])
    with pytest.raises(RolloutError, match=r"--cameras: unknown camera 'top_cam' \(this env has: .*static_cam"):
        check_cameras(cameras, ["static_cam", "top_cam"], key="--cameras")
    env.close()


def test_gif_round_trip_keeps_frames_size_and_timing(tmp_path: Path) -> None:
    colours = [(255, 0, 0), (0, 255, 0), (0, 0, 255), (250, 250, 250), (0, 0, 0)]
    frames = _solid(colours)  # (5, 12, 20, 3)
    out = write_video(frames, tmp_path / "clip.gif", fps=25)
    read, durations, size = _gif(out)
    assert size == (20, 12) and len(read) == 5 and durations == [40] * 5
    for got, colour in zip(read, colours):
        assert (got == colour).all()
    held = np.concatenate([frames, np.repeat(frames[-1:], 12, 0)])  # a 12-frame pause: merged, its time kept
    read, durations, _ = _gif(write_video(held, tmp_path / "held.gif", fps=25))
    assert len(read) == 5 and sum(durations) == 17 * 40
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.gif", "held.gif"]  # no temporary left


def test_mp4_round_trip_or_a_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    frames = _solid([(255, 0, 0), (0, 255, 0), (0, 0, 255), (250, 250, 250), (0, 0, 0), (255, 0, 0)], 15, 23)
    exe = ffmpeg_executable()
    if exe is not None:
        out = write_video(frames, tmp_path / "clip.mp4", fps=25)
        assert out.read_bytes()[4:8] == b"ftyp"
        decoded = subprocess.run([exe, "-loglevel", "error", "-i", str(out), "-f", "rawvideo", "-pix_fmt", "rgb24",
                                  "-"], capture_output=True, check=True).stdout
        back = np.frombuffer(decoded, np.uint8).reshape(-1, 16, 24, 3)  # padded to even sides for H.264
        assert len(back) == 6
        assert np.abs(back[:, :15, :23].astype(int) - frames.astype(int)).mean() < 8  # lossy, not far off
    monkeypatch.setattr("diwa.evaluation.video.ffmpeg_executable", lambda: None)
    with pytest.raises(VideoError, match=r"none\.mp4: MP4 needs ffmpeg \(pip install imageio-ffmpeg"):
        write_video(frames, tmp_path / "none.mp4", fps=25)
    assert not (tmp_path / "none.mp4").exists()


def test_video_and_model_reference_errors(tmp_path: Path) -> None:
    assert check_video_path("a/b.GIF").suffix == ".GIF"
    for bad in ("out.avi", "out"):
        with pytest.raises(VideoError, match="unknown video type"):
            check_video_path(bad)
    with pytest.raises(VideoError, match="non-empty"):
        write_video(np.zeros((0, 4, 4, 3), np.uint8), tmp_path / "empty.gif", fps=25)
    with pytest.raises(VideoError, match="uint8"):
        write_video(np.zeros((2, 4, 4, 3)), tmp_path / "float.gif", fps=25)
    assert parse_model_ref("diwa-open_drawer@champion") == ("diwa-open_drawer", "champion")
    for bad in ("diwa-open_drawer", "@champion", "diwa-open_drawer@", "a@b@c"):
        with pytest.raises(RolloutError, match="expected NAME@ALIAS"):
            parse_model_ref(bad)


def test_episodes_video_captions_and_holds_each_outcome() -> None:
    ep = [_solid([(90, 90, 90)] * 3, 8, 16), _solid([(90, 90, 90)] * 2, 8, 16)]  # 2 episodes, (L+1, 8, 16, 3)
    result = EvalResult(seeds=[5, 6], successes=[True, False], lengths=[2, 1], frames=ep)
    video = episodes_video(result, scale=4, pause=3)
    assert video.shape == (3 + 3 + 2 + 3, 32, 64, 3)
    assert (video[3:6, 0, 0] == SUCCESS_RGB).all() and (video[8:, 0, 0] == FAILURE_RGB).all()  # held, framed
    assert (video[:3, -1, -1] == 90).all() and (video[:3, 16, 32] == 90).all()  # the episode itself: no border
    assert not (video[0] == 90).all()  # its caption
    with pytest.raises(RolloutError, match="no episode was rendered"):
        episodes_video(EvalResult(seeds=[1], successes=[False], lengths=[3]))


# ---------------------------------------------------------------- the command on a tiny world model and policy


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A repo folder: params.yaml, an untrained tiny world model in data/ and a policy on its features."""
    root = tmp_path_factory.mktemp("rollout")
    shutil.copy(REPO / "params.yaml", root / "params.yaml")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        wm_cfg = WorldModelConfig(deter=8, stoch=2, classes=2, hidden=16)
        model = build_world_model(OBS, 7, wm_cfg)
    (root / "data").mkdir()
    torch.save(model_checkpoint(model, wm_cfg, 7), root / "data/world_model.pt")
    cfg = PolicyConfig(hidden=[16, 16], denoising_steps=3)
    policy = build_policy(cfg, model.rssm.feat_dim, 7, seed=0)
    torch.save(policy_checkpoint(policy, cfg, model.rssm.feat_dim, 7), root / "policy.pt")
    yield root


def _rollout(root: Path, *args: str) -> None:
    """`diwa rollout` in this process with root's params, 4-step episodes, two envs and unscaled video."""
    main(["rollout", "--params", str(root / "params.yaml"), "--set", "evaluate.max_steps=4",
          "--set", "evaluate.num_envs=2", "--scale", "1", *args])


def test_rollout_prints_each_episode_and_writes_both_cameras(tiny: Path, capsys: pytest.CaptureFixture[str],
                                                              one_thread: None) -> None:
    out = tiny / "watch.gif"
    _rollout(tiny, "--policy", str(tiny / "policy.pt"), "--skill", SKILL, "--episodes", "3", "--start-seed", "40",
             "--video", str(out), "--record", "2")
    lines = capsys.readouterr().out.splitlines()
    assert "from start seed 40 (--start-seed 40 repeats them)" in lines[0]
    assert lines[1:4] == [f"  seed {s}: failure in 4 steps" for s in (40, 41, 42)]  # untrained: never succeeds
    assert lines[4] == "success 0/3 = 0.00, 95% CI [0.00, 0.56]"
    assert lines[5].startswith(f"video: {out} (2 episode(s), 34 frames of 128x64, static_cam | gripper_cam)")
    frames, durations, size = _gif(out)
    assert size == (128, 64) and sum(durations) == 2 * (5 + 12) * 40  # 2 episodes of 5 frames + a 0.5 s hold
    first = frames[0]
    env = PlayTableEnv(obs_keys=("proprio",), image_size=64, skill=SKILL)
    env.reset(seed=40, options={"skill": SKILL})
    static, gripper = env.render_camera("static_cam"), env.render_camera("gripper_cam")
    env.close()
    below = slice(12, None)  # under the caption
    assert np.abs(first[below, :64].astype(int) - static[below]).mean() < 6  # GIF's palette: close, not exact
    assert np.abs(first[below, 64:].astype(int) - gripper[below]).mean() < 6
    assert np.abs(first[below, :64].astype(int) - gripper[below]).mean() > 20


@pytest.mark.parametrize(("args", "message"), [
    (["--policy", "missing.pt", "--skill", SKILL], "missing.pt: no such file"),
    (["--policy", "policy.pt", "--skill", "fly"], "--skill: fly not in env 'playtable' (allowed: open_drawer"),
    (["--policy", "policy.pt", "--skill", SKILL, "--video", "v.gif", "--cameras", "top_cam"],
     "--cameras: unknown camera 'top_cam'"),
    (["--policy", "policy.pt", "--skill", SKILL, "--video", "v.avi"], "v.avi: unknown video type '.avi'"),
    (["--model", "diwa-turn_on_led", "--skill", SKILL], "model 'diwa-turn_on_led': expected NAME@ALIAS"),
    (["--policy", "policy.pt", "--skill", SKILL, "--start-seed", "-1"], "--start-seed: must be >= 0"),
])
def test_rollout_errors_are_one_line(tiny: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
                                     args: list[str], message: str) -> None:
    monkeypatch.chdir(tiny)
    with pytest.raises(SystemExit) as exit_info:
        _rollout(tiny, *args)
    captured = capsys.readouterr()
    assert exit_info.value.code == 2 and captured.err.startswith("error: ") and message in captured.err, captured.err
    assert len(captured.err.strip().splitlines()) == 1 and captured.out == ""
    assert not (tiny / "v.gif").exists()


def test_registered_champion_rolls_out_and_logs_its_video(tiny: Path, capsys: pytest.CaptureFixture[str],
                                                          monkeypatch: pytest.MonkeyPatch, one_thread: None) -> None:
    import mlflow

    from diwa.compare import register_policy, search_pipeline_runs

    uri = f"sqlite:///{tiny / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    client = mlflow.MlflowClient(tracking_uri=uri)
    experiment = client.create_experiment("diwa", artifact_location=(tiny / "mlartifacts").as_uri())
    run = client.create_run(experiment)
    client.log_artifact(run.info.run_id, str(tiny / "policy.pt"), "policy")
    register_policy(client, run_id=run.info.run_id, artifact_path="policy/policy.pt", name=f"diwa-{SKILL}",
                    success_rate=0.5, code_version="test", tags={"diwa.skill": SKILL})
    client.set_terminated(run.info.run_id)

    _rollout(tiny, "--model", f"diwa-{SKILL}@champion", "--skill", SKILL, "--episodes", "2", "--start-seed", "40",
             "--mlflow")
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith(f"diwa-{SKILL}@champion (version 1) on {SKILL}: 2 episode(s) from start seed 40")
    assert lines[1:3] == [f"  seed {s}: failure in 4 steps" for s in (40, 41)]  # the file's policy, same starts
    run_id = lines[-1].split()[2]
    logged = client.get_run(run_id)
    assert logged.info.status == "FINISHED" and logged.info.run_name == f"rollout@{SKILL}"
    assert logged.data.tags["diwa.run_kind"] == "rollout" and logged.data.params["start_seed"] == "40"
    assert logged.data.metrics["success_rate"] == 0.0 and logged.data.metrics["episodes"] == 2
    assert {f.path for f in client.list_artifacts(run_id, "rollout")} == {"rollout/episodes.json",
                                                                            "rollout/rollout.gif"}
    assert search_pipeline_runs(client, "diwa") == []  # no pipeline run's: `diwa compare` does not list it

    with pytest.raises(SystemExit):
        _rollout(tiny, "--model", f"diwa-{SKILL}@best", "--skill", SKILL)
    assert "has no version with alias 'best'" in capsys.readouterr().err
