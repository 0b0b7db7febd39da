"""Configuration: TOML + environment overrides, and errors that name the key."""

import json
import re

import pytest

from services.cli import main
from trend_core.config import RENAMED, ConfigError, TrendConfig, load_config, parse_overrides
from trend_core.runfolder import config_sections


def test_defaults_are_the_papers():
    cfg = load_config(environ={})
    assert cfg.selection.keep_rate == 0.6 and cfg.selection.method == "tri" and cfg.bc.lambda_bc == 4.0
    assert (cfg.bc.demo_share_start, cfg.bc.demo_share_end, cfg.bc.demo_share_decay_steps) == (0.5, 0.25, 50_000)
    assert cfg.sac.batch_size == 512 and cfg.reward.segment_length == 50 and cfg.query.interval_steps == 5000
    assert (cfg.query.per_round, cfg.query.budget) == (100, 20_000)
    assert cfg.num_demos == 1  # button-press
    assert load_config(environ={}, overrides={"env": {"task": "hammer-v3"}}).num_demos == 3


def test_toml_file_then_environment_override(tmp_path):
    f = tmp_path / "exp.toml"
    f.write_text('[selection]\nmethod = "none"\nkeep_rate = 0.5\n[teacher]\neps = 0.2\n')
    cfg = load_config(f, environ={"TREND_TEACHER__EPS": "0.3", "TREND_SELECTION__METHOD": "rime", "PATH": "x"})
    assert cfg.selection.keep_rate == 0.5
    assert cfg.teacher.eps == 0.3 and cfg.selection.method == "rime"


@pytest.mark.parametrize("env,key", [
    ({"TREND_SELECTION__KEEP_RATE": "1.5"}, "selection.keep_rate"),
    ({"TREND_SELECTION__RIME__FLIP_TAU": "2"}, "selection.rime.flip_tau"),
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

    from services.config import load_service_config

    # Every command (trend train, trend up, each service) reads a config file with the service schema.
    files = sorted(Path(__file__).resolve().parents[1].joinpath("configs").glob("*.toml"))
    assert files
    for f in files:
        load_service_config(f, environ={})


@pytest.mark.parametrize("where", ["toml", "environment", "--set"])
def test_an_old_key_name_is_an_error_that_names_its_new_name(tmp_path, where):
    f = tmp_path / "old.toml"
    f.write_text('[reward]\nnum_interact = 2500\n' if where == "toml" else "")
    env = {"TREND_REWARD__NUM_INTERACT": "2500"} if where == "environment" else {}
    over = parse_overrides(["reward.num_interact=2500"]) if where == "--set" else None
    with pytest.raises(ConfigError, match=r"'reward\.num_interact' was renamed 'query\.interval_steps'"):
        load_config(f, environ=env, overrides=over)


def test_every_renamed_key_points_at_a_key_that_exists():
    for old, new in RENAMED.items():
        node = load_config(environ={}).model_dump()
        for part in new.split("."):
            node = node[part]  # KeyError: the table names a key the config does not have
        with pytest.raises(ConfigError, match=re.escape(f"'{old}' was renamed '{new}'")):
            load_config(environ={}, overrides=parse_overrides([f"{old}={json.dumps(node)}"]))


def test_a_stored_config_from_before_the_renames_loads_under_the_new_names(tmp_path):
    old = load_config(environ={}).model_dump(mode="json")
    for section in ("selection", "query"):
        old.pop(section)
    old["reward"] |= {"num_interact": 1234, "reward_batch": 56, "max_feedback": 789, "selector": "rime",
                      "gamma": 0.7, "warmup_epochs": 3, "rime_flip_tau": 0.01, "normalize": "std"}
    old["query"] = {"sampling": "uniform"}
    old["bc"] |= {"alpha_start": 0.4}
    old["bc"].pop("demo_share_start")
    old["sac"].pop("reward_normalize")
    f = tmp_path / "config.json"
    f.write_text(json.dumps(old))
    cfg = load_config(f, environ={})
    assert (cfg.query.interval_steps, cfg.query.per_round, cfg.query.budget, cfg.query.sampling) == (
        1234, 56, 789, "uniform")
    assert (cfg.selection.method, cfg.selection.keep_rate, cfg.selection.keep_rate_warmup_epochs) == ("rime", 0.7, 3)
    assert cfg.selection.rime.flip_tau == 0.01 and cfg.sac.reward_normalize == "std"
    assert cfg.bc.demo_share_start == 0.4
    # a checkpoint's or bench record's copy is read the same way
    assert TrendConfig.model_validate(config_sections(old, TrendConfig)) == cfg
