"""One source for each default: the run's MPC defaults are `MPCSettings`' own, and a scenario's
sensor noise is the run's unless ``--noise`` says otherwise."""
from pathlib import Path
from types import SimpleNamespace

import pytest

from controllers.mpc import MPCSettings
from launcher.config import RunConfig
from launcher.system import mpc_settings

ROOT = Path(__file__).resolve().parents[1]


def test_the_runs_mpc_settings_are_the_mpc_defaults():
    box = SimpleNamespace(u_min=MPCSettings.u_min, u_max=MPCSettings.u_max)
    assert mpc_settings(RunConfig(), box) == MPCSettings()
    assert MPCSettings().block_periods == (1, 1, 1, 1, 2, 2, 4, 4) and MPCSettings().eta == 0.01


@pytest.mark.parametrize("noise", [3e-5, 0.0])
def test_a_scenarios_sensor_noise_is_the_runs(tmp_path, noise):
    text = (ROOT / "scenarios" / "paper.toml").read_text()
    assert "noise_sigma_m = 1e-5" in text
    path = tmp_path / "noisy.toml"
    path.write_text(text.replace("noise_sigma_m = 1e-5", f"noise_sigma_m = {noise!r}"))
    assert RunConfig(scenario=str(path)).noise == noise
    assert RunConfig(scenario=str(path), noise=2e-6).noise == 2e-6
    assert RunConfig().noise == 1e-5
