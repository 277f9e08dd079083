"""params.yaml models: loading, overrides, one-line error messages, hashing."""
from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from diwa.config import (DemosConfig, Params, PolicyConfig, load_params, load_section, params_hash,
                         resolve_device, section_hash)
from diwa.errors import ConfigError

REPO_PARAMS = Path(__file__).resolve().parents[1] / "params.yaml"


def _write(tmp_path: Path, mutate: dict[str, dict[str, object]] | None = None, text: str | None = None) -> Path:
    path = tmp_path / "params.yaml"
    if text is None:
        data = yaml.safe_load(REPO_PARAMS.read_text())
        for section, values in (mutate or {}).items():
            data[section].update(values)
        text = yaml.safe_dump(data)
    path.write_text(text)
    return path


def test_repo_params_load() -> None:
    params = load_params(REPO_PARAMS)
    raw = yaml.safe_load(REPO_PARAMS.read_text())
    assert params.env.name == raw["env"]["name"] == "playtable"
    assert params.finetune.ft_denoising_steps == raw["finetune"]["ft_denoising_steps"]
    assert params.imagination.dynamics == raw["imagination"]["dynamics"]
    assert params.demos.skills == raw["demos"]["skills"] and len(params.demos.skills) == 8


def test_unknown_key_names_path_and_allowed(tmp_path: Path) -> None:
    path = _write(tmp_path, {"demos": {"episodez": 3}})
    with pytest.raises(ConfigError) as e:
        load_params(path)
    msg = str(e.value)
    assert f"{path}: demos.episodez: unknown key" in msg
    assert "(allowed: episodes, expert_noise, keep_failures, max_steps, post_success_steps, skills)" in msg
    assert len(msg.splitlines()) == 1


def test_wrong_type_names_path_and_expected(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as e:
        load_params(_write(tmp_path, {"play": {"episodes": "many"}}))
    assert "play.episodes: expected an integer, got 'many'" in str(e.value)


def test_bad_literal_lists_allowed_values(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as e:
        load_params(_write(tmp_path, {"policy": {"backbone": "cnn"}}))
    assert "policy.backbone: must be one of 'mlp', 'unet1d', 'transformer', 'gaussian', got 'cnn'" in str(e.value)


def test_obs_keys_are_checked_against_the_env_spec(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as e:  # the env's declared observations, not a fixed list in config.py
        load_params(_write(tmp_path, {"env": {"obs_keys": ["depth"]}}))
    assert ("env.obs_keys: 'depth' not among the observations of env 'playtable' "
            "(valid: proprio, scene, blocks, rgb_static, rgb_gripper)") in str(e.value)
    with pytest.raises(ConfigError, match=r"dynamics\.keys: 'rgb_static' not among the vector observations of env "
                                          r"'playtable' \(valid: proprio, scene, blocks\)"):
        load_params(REPO_PARAMS, ["dynamics.keys=[proprio, rgb_static]"])
    with pytest.raises(ConfigError, match=r"gate\.scene_key: 'state' not among the vector observations"):
        load_params(REPO_PARAMS, ["gate.scene_key=state"])
    external = load_params(REPO_PARAMS, ["env.name=external_env:register", "env.obs_keys=[proprio, scene]",
                                         "env.options={}", "play.agent_options={}", "dynamics.keys=[scene]",
                                         "world_model.obs_keys=[scene]"])
    assert external.env.obs_keys == ["proprio", "scene"] and external.env.options == {}  # no options model: as given
    with pytest.raises(ConfigError, match=r"env\.obs_keys: 'blocks' not among the observations of env 'point_reach' "
                                          r"\(valid: proprio, scene\)"):
        load_params(REPO_PARAMS, ["env.name=external_env:register", "play.agent_options={}"])


def test_env_options_are_the_env_factorys_and_hash_as_before(tmp_path: Path) -> None:
    params = load_params(REPO_PARAMS)
    assert params.env.options == {"frame_skip": 20}
    # hashes inside recorded data (play.hdf5's params_hash) see options flat, as the section was before env.options
    flat = {"name": "playtable", "obs_keys": ["proprio", "scene", "blocks"], "image_size": 64, "frame_skip": 20,
            "render_backend": "auto"}
    assert params.env.hash_view() == flat
    assert params_hash(params, ["env"]) == "c5aa2b53b687"  # the hash dvc.lock's latents/play.hdf5 was written with
    assert load_params(REPO_PARAMS, ["env.options={}"]).env.options == {"frame_skip": 20}  # defaults filled in
    assert load_params(REPO_PARAMS, ["env.options.frame_skip=5"]).env.options == {"frame_skip": 5}
    with pytest.raises(ConfigError, match=r"env\.options\.frame_skip: must be >= 1, got 0"):
        load_params(REPO_PARAMS, ["env.options.frame_skip=0"])
    with pytest.raises(ConfigError, match=r"env\.options\.substeps: unknown key \(allowed: frame_skip\)"):
        load_params(REPO_PARAMS, ["env.options.substeps=3"])
    with pytest.raises(ConfigError, match=r"env: frame_skip moved to env\.options\.frame_skip"):
        load_params(_write(tmp_path, {"env": {"frame_skip": 20}}))


def test_online_skills_follow_demos_skills_unless_set(tmp_path: Path) -> None:
    narrowed = load_params(REPO_PARAMS, ["demos.skills=[open_drawer]", "online.skills=null"])
    assert narrowed.online.skills == ["open_drawer"]
    unset = _write(tmp_path, {"demos": {"skills": ["turn_on_led"]}, "online": {"skills": None}})
    assert load_params(unset).online.skills == ["turn_on_led"]
    assert load_params(REPO_PARAMS, ["online.skills=[]"]).online.skills == []
    text = REPO_PARAMS.read_text()  # DVC's finetune_online matrix reads the alias of demos.skills
    assert "skills: &skills [" in text and "skills: *skills" in text


def test_one_line_per_problem(tmp_path: Path) -> None:
    path = _write(tmp_path, {"play": {"episodes": 0}, "policy": {"backbone": "cnn"}})
    with pytest.raises(ConfigError) as e:
        load_params(path)
    lines = str(e.value).splitlines()
    assert len(lines) == 2
    assert any("play.episodes: must be >= 1, got 0" in line for line in lines)
    assert any("policy.backbone: must be one of 'mlp', 'unet1d', 'transformer', 'gaussian'" in line for line in lines)


def test_cross_field_constraints() -> None:
    with pytest.raises(ConfigError, match=r"policy: execute \(8\) must be <= chunk \(4\)"):
        load_params(REPO_PARAMS, ["policy.execute=8"])
    with pytest.raises(ConfigError, match="ft_denoising_steps .* must be <= policy.denoising_steps"):
        load_params(REPO_PARAMS, ["policy.denoising_steps=5", "finetune.ft_denoising_steps=8"])
    with pytest.raises(ConfigError, match=r"online.skills \['stack_blocks'\] are not in demos.skills"):
        load_params(REPO_PARAMS, ["online.skills=[open_drawer, stack_blocks]"])


def test_online_keys_of_the_finetune_section_point_to_their_new_section(tmp_path: Path) -> None:
    data = yaml.safe_load(REPO_PARAMS.read_text())
    data["finetune"]["online_envs"] = data["online"].pop("envs")  # a params.yaml from before the online section
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match="finetune: online_envs moved to online.envs"):
        load_params(path)


@pytest.mark.parametrize("section, key, value, message", [
    ("finetune", "dynamics", "state", "finetune: dynamics moved to imagination.dynamics"),
    ("finetune", "success_threshold", 0.5, "finetune: success_threshold moved to imagination.success_threshold"),
    ("finetune", "execution_noise", 0.0, r"finetune: execution_noise was removed \(measured worse"),
    ("world_model", "overshoot_horizon", 4, "world_model: overshoot_horizon was removed"),
    ("evaluate", "branch_episodes", 10, "evaluate: branch_episodes moved to bench/probes/imagination_fidelity.py"),
])
def test_keys_of_an_older_params_file_say_where_they_went(tmp_path: Path, section: str, key: str, value: object,
                                                          message: str) -> None:
    data = yaml.safe_load(REPO_PARAMS.read_text())
    data[section][key] = value
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=message):
        load_params(path)


@pytest.mark.parametrize("device", ["cpu", "auto", "cuda", "cuda:1", "mps"])
def test_device_specs_accepted(device: str) -> None:
    assert load_params(REPO_PARAMS, [f"device={device}"]).device == device


def test_bad_device_rejected() -> None:
    with pytest.raises(ConfigError, match="device: must be one of 'cpu', 'auto', 'cuda', 'cuda:N', 'mps', got 'gpu'"):
        load_params(REPO_PARAMS, ["device=gpu"])


def test_overrides() -> None:
    params = load_params(REPO_PARAMS, ["demos.episodes=3", "env.obs_keys=[proprio]", "finetune.target_kl=null",
                                       "world_model.lr=1e-3", "policy.hidden.0=64"])
    assert params.demos.episodes == 3
    assert params.env.obs_keys == ["proprio"]
    assert params.finetune.target_kl is None
    assert params.world_model.lr == pytest.approx(1e-3)
    assert params.policy.hidden[0] == 64


@pytest.mark.parametrize("override, needle", [
    ("demos.episodez=3", "unknown key 'demos.episodez' (allowed: episodes, expert_noise"),
    ("bogus.x=1", "unknown key 'bogus'"),
    ("env.name.x=1", "'env.name.x' does not exist"),
    ("demos.episodes", "expected key.path=value"),
])
def test_bad_override_path(override: str, needle: str) -> None:
    with pytest.raises(ConfigError) as e:
        load_params(REPO_PARAMS, [override])
    assert needle in str(e.value)
    assert override in str(e.value)


def test_override_value_is_validated() -> None:
    with pytest.raises(ConfigError, match="demos.episodes: expected an integer, got 'lots'"):
        load_params(REPO_PARAMS, ["demos.episodes=lots"])


def test_load_section_validates_only_that_section(tmp_path: Path) -> None:
    data = yaml.safe_load(REPO_PARAMS.read_text())
    data["play"]["episodes"] = "broken"
    data["future_stage"] = {"anything": 1}
    path = _write(tmp_path, text=yaml.safe_dump(data))
    demos = load_section(path, "demos", ["demos.episodes=2"])
    assert isinstance(demos, DemosConfig) and demos.episodes == 2
    with pytest.raises(ConfigError, match=r"play\.episodes: expected an integer, got 'broken'"):
        load_section(path, "play")
    with pytest.raises(ConfigError, match="not in section 'demos'"):
        load_section(path, "demos", ["play.episodes=2"])
    with pytest.raises(ConfigError, match="unknown section 'nope'"):
        load_section(path, "nope")


def test_section_hash_stable_and_sensitive() -> None:
    a = load_params(REPO_PARAMS)
    b = load_params(REPO_PARAMS)
    assert section_hash(a.policy) == section_hash(b.policy)
    assert len(section_hash(a.policy)) == 12
    c = load_params(REPO_PARAMS, ["policy.lr=2e-4"])
    assert section_hash(c.policy) != section_hash(a.policy)
    assert section_hash(c.demos) == section_hash(a.demos)
    assert section_hash(c.policy, exclude=["lr"]) == section_hash(a.policy, exclude=["lr"])  # e.g. a resume key
    assert section_hash(PolicyConfig()) == section_hash(PolicyConfig())


def test_params_hash() -> None:
    a = load_params(REPO_PARAMS)
    assert params_hash(a, ["demos", "env"]) == params_hash(load_params(REPO_PARAMS), ["env", "demos"])
    assert params_hash(a, ["demos"]) != params_hash(load_params(REPO_PARAMS, ["seed=1"]), ["demos"])
    assert params_hash(a, ["demos"]) == params_hash(load_params(REPO_PARAMS, ["policy.lr=2e-4"]), ["demos"])
    with pytest.raises(ConfigError, match="unknown section"):
        params_hash(a, ["nope"])


def test_missing_file(tmp_path: Path) -> None:
    missing = tmp_path / "nope.yaml"
    with pytest.raises(ConfigError, match=f"{missing}: file not found"):
        load_params(missing)
    with pytest.raises(ConfigError, match="file not found"):
        load_section(missing, "demos")


def test_bad_yaml(tmp_path: Path) -> None:
    path = _write(tmp_path, text="seed: 0\nenv: [unclosed\n")
    with pytest.raises(ConfigError) as e:
        load_params(path)
    assert str(e.value).startswith(f"{path}: invalid YAML at line")


def test_top_level_must_be_mapping(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="expected a mapping of sections"):
        load_params(_write(tmp_path, text="- 1\n- 2\n"))


def test_missing_section(tmp_path: Path) -> None:
    data = yaml.safe_load(REPO_PARAMS.read_text())
    del data["evaluate"]
    with pytest.raises(ConfigError, match="evaluate: missing required key"):
        load_params(_write(tmp_path, text=yaml.safe_dump(data)))


def test_resolve_device() -> None:
    import torch

    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto") == torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="CUDA is not available"):
            resolve_device("cuda")
    with pytest.raises(ConfigError, match="must be one of"):
        resolve_device("tpu")


@pytest.fixture
def exact_matmuls():
    """Put torch's float32 matmul precision back to its default after the test."""
    import torch

    yield
    torch.set_float32_matmul_precision("highest")


def test_medium_matmul_precision_is_kept_only_where_it_keeps_float32s_error(exact_matmuls: None,
                                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    import torch

    import diwa.config as config

    cpu = torch.device("cpu")
    assert config.set_matmul_precision("highest", cpu) == "highest" == torch.get_float32_matmul_precision()
    exact = config.matmul_error(cpu)
    assert exact < 1e-6  # float32's rounding, against float64
    resolve_device("cpu", "medium")
    assert torch.get_float32_matmul_precision() in ("medium", "highest")
    assert config.matmul_error(cpu) <= config.MATMUL_ERROR_BOUND * exact  # whatever was kept, float32's error
    # where "medium" really rounds to bfloat16 (~1e-3), the check keeps "highest"
    monkeypatch.setattr(config, "matmul_error",
                        lambda device: 2e-3 if torch.get_float32_matmul_precision() == "medium" else 2e-7)
    assert config.set_matmul_precision("medium", cpu) == "highest" == torch.get_float32_matmul_precision()


def test_matmul_precision_is_a_top_level_param_every_stage_sees(tmp_path: Path) -> None:
    from diwa.config import load_stage_params

    assert load_stage_params(REPO_PARAMS, ["finetune"]).matmul_precision == "medium"
    data = yaml.safe_load(REPO_PARAMS.read_text())
    data["matmul_precision"] = "bf16"
    with pytest.raises(ConfigError, match="matmul_precision"):
        load_params(_write(tmp_path, text=yaml.safe_dump(data)))


def test_stage_params_validate_only_their_sections(tmp_path: Path) -> None:
    from diwa.config import load_stage_params

    data = yaml.safe_load(REPO_PARAMS.read_text())
    data["world_model"]["deter"] = "not a number"  # broken, but not this stage's business
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(data))
    params = load_stage_params(path, ["env", "play"], ["play.episodes=3"])
    assert params.play.episodes == 3 and params.seed == data["seed"]
    with pytest.raises(ConfigError, match="unknown key 'world_model'"):
        load_stage_params(path, ["env", "play"], ["world_model.deter=8"])
    data["play"]["episodes"] = 0
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=r"play\.episodes: must be >= 1, got 0"):
        load_stage_params(path, ["env", "play"])


@pytest.mark.parametrize("seeds, needle", [([], "must not be empty"), ([0, 0], "distinct"), ([-1], "non-negative")])
def test_seeds_must_be_a_non_empty_list_of_distinct_seeds(tmp_path: Path, seeds: list[int], needle: str) -> None:
    data = yaml.safe_load(REPO_PARAMS.read_text())
    data["seeds"] = seeds
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=needle) as e:
        load_params(path)
    assert "seeds" in str(e.value)
    assert load_params(REPO_PARAMS).seeds == [0]


DERIVED = {"env.options": {"frame_skip": 20},  # {} completed by PlayTableOptions' defaults
           "online.skills": DemosConfig().skills}  # null: demos.skills


def test_every_pydantic_default_is_the_value_in_params_yaml() -> None:
    """params.yaml is the default run: every section model carries the same defaults, and no key is left out."""
    from pydantic import BaseModel
    from pydantic_core import PydanticUndefined

    from diwa.config import SECTIONS, Params

    data = yaml.safe_load((Path(__file__).resolve().parents[1] / "params.yaml").read_text())
    differ = []
    fields = [(None, name, info) for name, info in Params.model_fields.items() if name not in SECTIONS]
    fields += [(section, name, info) for section, model in SECTIONS.items() for name, info in model.model_fields.items()]
    for section, name, info in fields:
        where = data if section is None else data[section]
        key = name if section is None else f"{section}.{name}"
        assert name in where, f"{key} has no value in params.yaml"
        if info.default is PydanticUndefined and info.default_factory is None:
            continue  # required: params.yaml alone says it
        default = info.default_factory() if info.default_factory is not None else info.default
        if isinstance(default, BaseModel):  # a nested section (language.text_noise): compare its fields
            default = default.model_dump()
        if key in DERIVED:  # a default completed on load: what it loads as is params.yaml's value
            default = DERIVED[key]
        if default != where[name]:
            differ.append(f"{key}: pydantic {default!r}, params.yaml {where[name]!r}")
    assert not differ, "\n".join(differ)
    for section, model in SECTIONS.items():  # and nothing in params.yaml that no model reads
        assert set(data[section]) <= set(model.model_fields), section


def test_stage_params_reject_an_unknown_top_level_key(tmp_path: Path) -> None:
    """A misspelt section stops every stage (not only those that read it), naming the allowed ones."""
    from diwa.config import load_stage_params

    data = yaml.safe_load(REPO_PARAMS.read_text())
    data["dynamcs"] = data.pop("dynamics")
    data["world_model"]["deter"] = "not a number"  # another stage's broken section still does not stop this one
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError) as e:
        load_stage_params(path, ["env", "play"])
    assert str(e.value) == (f"{path}: dynamcs: unknown key (allowed: classifier, demos, device, dynamics, env, "
                            "evaluate, finetune, gate, imagination, language, matmul_precision, online, play, policy, seed, seeds, tracking, "
                            "world_model)")
    data["dynamics"] = data.pop("dynamcs")
    path.write_text(yaml.safe_dump(data))
    assert load_stage_params(path, ["env", "play"]).play.episodes == data["play"]["episodes"]


@pytest.mark.parametrize("load", ["full", "stage"])
def test_agent_options_override_is_checked_by_the_play_agents_model(load: str) -> None:
    from diwa.config import load_stage_params

    def loaded(*overrides: str) -> dict[str, object]:
        params = (load_params(REPO_PARAMS, overrides) if load == "full"
                  else load_stage_params(REPO_PARAMS, ["env", "play"], overrides))
        return params.play.agent_options

    assert loaded() == yaml.safe_load(REPO_PARAMS.read_text())["play"]["agent_options"]
    assert loaded("play.agent_options.fumble_prob=0.2") == {
        "fumble_prob": 0.2, "tilt_prob": 0.3, "jitter_prob": 0.3, "jitter_std": 0.3}
    assert loaded("play.agent_options.fumble_offset=[0.01, 0.05]")["fumble_offset"] == [0.01, 0.05]
    assert loaded("play.agent_options.abandon_prob=1")["abandon_prob"] == 1.0  # typed by the model: a float
    with pytest.raises(ConfigError) as e:
        loaded("play.agent_options.fumble_prb=0.2")
    assert str(e.value) == (f"{REPO_PARAMS}: play.agent_options.fumble_prb: unknown key (allowed: abandon_prob, "
                            "fumble_offset, fumble_prob, jitter_prob, jitter_std, tilt_max, tilt_prob)")


@pytest.mark.parametrize("override, message", [
    ("fumble_prob=1.5", "play.agent_options.fumble_prob: must be <= 1.0, got 1.5"),
    ("tilt_prob=-0.1", "play.agent_options.tilt_prob: must be >= 0.0, got -0.1"),
    ("jitter_std=-1", "play.agent_options.jitter_std: must be >= 0.0, got -1"),
    ("tilt_max=-0.5", "play.agent_options.tilt_max: must be >= 0.0, got -0.5"),
    ("jitter_prob=often", "play.agent_options.jitter_prob: expected a number, got 'often'"),
    ("fumble_offset=[0.06, 0.02]", "play.agent_options.fumble_offset: must be [low, high] with 0 <= low <= high, "
                                   "got [0.06, 0.02]"),
    ("fumble_offset=[-0.01, 0.02]", "play.agent_options.fumble_offset: must be [low, high] with 0 <= low <= high"),
    ("fumble_offset=[0.02]", "play.agent_options.fumble_offset: must have at least 2 items, got [0.02]"),
    ("partial_prob=0.3", "play.agent_options: partial_prob was removed (measured worse: docs/experiments.md)"),
])
def test_bad_agent_options_get_one_line(override: str, message: str) -> None:
    with pytest.raises(ConfigError) as e:
        load_params(REPO_PARAMS, [f"play.agent_options.{override}"])
    assert str(e.value).startswith(f"{REPO_PARAMS}: {message}") and len(str(e.value).splitlines()) == 1


def test_another_envs_agent_options_follow_its_own_model(monkeypatch: pytest.MonkeyPatch) -> None:
    """An env without a play_options model takes a plain dict; one with a model is checked by it, not PlayTable's."""
    import dataclasses

    from pydantic import BaseModel, ConfigDict

    from diwa.envs import registry

    class WanderOptions(BaseModel):
        model_config = ConfigDict(extra="forbid")
        speed: float = 1.0

    external = registry.get_env_spec("external_env:register")
    assert external.play_options is None
    params = load_params(REPO_PARAMS, ["env.name=external_env:register", "env.obs_keys=[proprio, scene]",
                                       "play.agent_options={}",
                                       "play.agent_options.mood=restless"])
    assert params.play.agent_options == {"mood": "restless"}  # unchecked, handed to the agent as given
    monkeypatch.setitem(registry._REGISTRY, "wander", dataclasses.replace(external, play_options=WanderOptions))
    params = load_params(REPO_PARAMS, ["env.name=wander", "env.obs_keys=[scene]", "play.agent_options={speed: 2}"])
    assert params.play.agent_options == {"speed": 2.0}
    with pytest.raises(ConfigError, match=r"play\.agent_options\.fumble_prob: unknown key \(allowed: speed\)"):
        load_params(REPO_PARAMS, ["env.name=wander", "env.obs_keys=[scene]", "play.agent_options={fumble_prob: 0.3}"])
