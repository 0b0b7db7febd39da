"""bf16 = "auto": bf16 autocast only where the device computes bf16 in hardware (on a CPU without
AMX / AVX-512 BF16 it ran 6x slower than fp32), and the run's provenance says which it had."""

import warnings
from pathlib import Path

import pytest
import torch

from trend_core.config import ConfigError, RewardConfig, SACConfig, SelectionConfig, load_config
from trend_core.kernels import use_bf16
from trend_core.provenance import cpu_flags, cpu_has_native_bf16, device_info
from trend_core.reward import RewardEnsemble
from trend_core.reward_training import RewardTrainer
from trend_core.sac import SAC

CPU = torch.device("cpu")


def _flags_from_proc() -> set[str]:
    text = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    line = next((ln for ln in text.splitlines() if ln.startswith("flags")), "flags :")
    return set(line.split(":", 1)[1].split())


def test_the_cpu_reports_bf16_units_exactly_when_its_flags_name_amx_or_avx512_bf16():
    flags = _flags_from_proc()
    assert cpu_flags() == flags
    assert cpu_has_native_bf16() == bool(flags & {"amx_bf16", "avx512_bf16"})
    assert device_info("cpu")["bf16_native"] == cpu_has_native_bf16()


def test_auto_resolves_to_the_hardware_and_explicit_settings_are_kept():
    native = cpu_has_native_bf16()
    assert use_bf16("auto", CPU) is native
    assert use_bf16(False, CPU) is False
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert use_bf16(True, CPU) is True  # a config that says true keeps its numerics
    slow = [w for w in caught if "without bf16 units" in str(w.message)]
    assert len(slow) == (0 if native else 1)


def test_sac_and_the_reward_trainer_autocast_as_the_setting_resolves():
    native = cpu_has_native_bf16()
    sac = SAC(6, 2, SACConfig(hidden=16, bf16="auto"), CPU)
    trainer = RewardTrainer(RewardEnsemble(6, 2, 3, 16, 2), RewardConfig(hidden=16, bf16="auto"),
                            SelectionConfig(), CPU)
    assert sac.bf16 is native and trainer.bf16 is native
    with sac._autocast():
        assert torch.is_autocast_enabled("cpu") is native
    assert SAC(6, 2, SACConfig(hidden=16, bf16=False), CPU).bf16 is False


def test_a_bf16_value_other_than_true_false_or_auto_stops_the_config_naming_the_key():
    assert load_config(environ={}, overrides={"sac": {"bf16": "auto"}}).sac.bf16 == "auto"
    with pytest.raises(ConfigError, match="sac.bf16"):
        load_config(environ={}, overrides={"sac": {"bf16": "sometimes"}})


def test_the_provenance_names_the_instruction_set_the_cpu_kernels_dispatch_to():
    import torch

    info = device_info("cpu")
    # The same model name ("AMD EPYC") has come with AVX2 and AVX-512 here, and fp32 bits differ.
    assert info["isa"] == torch.backends.cpu.get_cpu_capability()
    needs = {"AVX512": "avx512f", "AVX2": "avx2"}.get(info["isa"])
    if needs is not None and Path("/proc/cpuinfo").exists():
        assert needs in _flags_from_proc(), f"torch dispatches {info['isa']} on a CPU without {needs}"
