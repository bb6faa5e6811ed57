"""Settings: every ODOVIZ_* variable is read in one place (settings_from_env), validated and named
in errors; a Settings built in code never looks at the process environment."""

from __future__ import annotations

from pathlib import Path

import pytest

from odoviz_server.errors import ConfError
from odoviz_server.settings import DEFAULT_JOB_WORKERS, ENV_NAMES, Settings, settings_from_env


def test_job_workers_come_from_the_environment() -> None:
    assert settings_from_env({}).job_workers == DEFAULT_JOB_WORKERS == 2
    assert settings_from_env({"ODOVIZ_JOB_WORKERS": "5"}).job_workers == 5
    assert settings_from_env({"ODOVIZ_JOB_WORKERS": ""}).job_workers == 2  # empty = unset
    assert settings_from_env({"ODOVIZ_JOB_WORKERS": "5"}, job_workers=1).job_workers == 1  # overrides win


@pytest.mark.parametrize("text", ["0", "-1", "two", "1.5"])
def test_a_bad_job_worker_count_names_the_variable(text: str) -> None:
    with pytest.raises(ConfError, match="ODOVIZ_JOB_WORKERS"):
        settings_from_env({"ODOVIZ_JOB_WORKERS": text})


def test_settings_in_code_ignore_the_process_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("ODOVIZ_STATE_DIR", str(tmp_path / "from-env"))
    monkeypatch.setenv("ODOVIZ_JOB_WORKERS", "7")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    built = Settings(data_root=tmp_path)
    assert built.state_dir == tmp_path / "home" / ".cache" / "odoviz-server" and built.job_workers == 2
    read = settings_from_env()
    assert read.state_dir == tmp_path / "from-env" and read.job_workers == 7


def test_every_field_has_its_variable() -> None:
    """A new field must be readable from the environment (or explicitly not): keep ENV_NAMES complete."""
    assert set(ENV_NAMES) == set(Settings.model_fields) - {"memory_trajectories"}
    assert all(name.startswith("ODOVIZ_") for name in ENV_NAMES.values())
