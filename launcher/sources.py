"""Where a run's model comes from (docs/design.md sections 3, 10): ``--scenario`` names a
built-in scenario ("paper"), a scenario FILE.toml, or a model directory in the
`export-model` format (Matrix Market + model.json, plant/model.py `load_model`: a model built
by `export-model` or by another FE code). Both are data only: nothing read runs code.
"""
from __future__ import annotations

import json
from pathlib import Path


def is_model_dir(name: str) -> bool:
    return Path(str(name)).is_dir()


def source_path(name: str) -> Path:
    """The file whose change changes the source: the TOML, or the directory's model.json."""
    from plant.scenario import scenario_path

    return Path(name) / "model.json" if is_model_dir(name) else scenario_path(name)


def source_info(name: str) -> tuple:
    """(number of subsystems S, the ``[run]`` values, the DIC noise σ [m]) of a scenario or
    model directory, validated (ScenarioError / ModelFormatError / launcher.config.ConfigError
    naming the file); a model directory has no ``[run]`` section."""
    from launcher.config import validate_run_section
    from plant.model import ModelFormatError
    from plant.scenario import load_scenario

    if is_model_dir(name):
        path = Path(name) / "model.json"
        try:
            doc = json.loads(path.read_text())
        except FileNotFoundError:
            raise ModelFormatError(f"{path}: missing file (a model directory holds model.json "
                                   "and the .mtx files that `export-model` writes)") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ModelFormatError(f"{path}: not valid JSON: {e}") from None
        S = doc.get("n_subsystems") if isinstance(doc, dict) else None
        if isinstance(S, bool) or not isinstance(S, int) or S < 1:
            raise ModelFormatError(f"{path}: n_subsystems: must be a positive integer, got {S!r}")
        noise = doc.get("noise_sigma_m", 1e-5)
        if isinstance(noise, bool) or not isinstance(noise, (int, float)) or not noise >= 0:
            raise ModelFormatError(f"{path}: noise_sigma_m: must be a number >= 0, got {noise!r}")
        return S, {}, float(noise)
    sc = load_scenario(name)
    return (sc.n_subsystems, validate_run_section(dict(sc.run), sc.source),
            float(sc.sensors.noise_sigma_m))


def load_source_model(name: str):
    """The ReflectorModel of a scenario (built) or a model directory (loaded and validated)."""
    from plant.model import build_model, load_model
    from plant.scenario import load_scenario

    if is_model_dir(name):
        return load_model(name)
    return build_model(load_scenario(name))
