"""Configuration: TOML + environment overrides, and errors that name the key."""

import pytest

from services.cli import main
from trend_core.config import ConfigError, load_config


def test_defaults_are_the_papers():
    cfg = load_config(environ={})
    assert cfg.reward.gamma == 0.6 and cfg.reward.selector == "tri" and cfg.bc.lambda_bc == 4.0
    assert (cfg.bc.alpha_start, cfg.bc.alpha_end, cfg.bc.alpha_decay_steps) == (0.5, 0.25, 50_000)
    assert cfg.sac.batch_size == 512 and cfg.reward.segment_length == 50 and cfg.reward.num_interact == 5000
    assert cfg.num_demos == 1  # button-press
    assert load_config(environ={}, overrides={"env": {"task": "hammer-v3"}}).num_demos == 3


def test_toml_file_then_environment_override(tmp_path):
    f = tmp_path / "exp.toml"
    f.write_text('[reward]\nselector = "none"\ngamma = 0.5\n[teacher]\neps = 0.2\n')
    cfg = load_config(f, environ={"TREND_TEACHER__EPS": "0.3", "TREND_REWARD__SELECTOR": "rime", "PATH": "x"})
    assert cfg.reward.gamma == 0.5
    assert cfg.teacher.eps == 0.3 and cfg.reward.selector == "rime"


@pytest.mark.parametrize("env,key", [
    ({"TREND_REWARD__GAMMA": "1.5"}, "reward.gamma"),
    ({"TREND_ENV__TASK": "reach-v2"}, "env.task"),
    ({"TREND_SAC__BATCH_SIZE": "many"}, "sac.batch_size"),
    ({"TREND_REWARD__NO_SUCH_KEY": "1"}, "reward.no_such_key"),
])
def test_bad_value_names_the_key(env, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config(environ=env)


def test_broken_toml_and_missing_file_are_clear_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[reward\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad, environ={})
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml", environ={})


def test_cli_stops_at_start_naming_the_key(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("TREND_TEACHER__EPS", "2")
    rc = main(["train", "--run-dir", str(tmp_path / "r"), "--no-progress"])
    assert rc == 2
    assert "teacher.eps" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()  # nothing started


def test_shipped_configs_all_validate():
    from pathlib import Path

    files = sorted(Path(__file__).resolve().parents[1].joinpath("configs").glob("*.toml"))
    assert files
    for f in files:
        load_config(f, environ={})
