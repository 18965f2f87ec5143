"""Where the persistent compilation cache lives, and that it can be switched off (jaxdem/compile_cache.py)."""

from pathlib import Path

import pytest

from jaxdem import compile_cache


def test_the_environment_chooses_the_folder(monkeypatch, tmp_path):
    monkeypatch.setenv("JAXDEM_COMPILATION_CACHE", str(tmp_path / "xla"))
    assert compile_cache.cache_dir() == tmp_path / "xla"
    monkeypatch.delenv("JAXDEM_COMPILATION_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compile_cache.cache_dir() == tmp_path / "xdg" / "jaxdem" / "xla"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert compile_cache.cache_dir() == Path.home() / ".cache" / "jaxdem" / "xla"


@pytest.mark.parametrize("value", ["off", "0", "", "OFF", "no"])
def test_it_can_be_switched_off(monkeypatch, value):
    monkeypatch.setenv("JAXDEM_COMPILATION_CACHE", value)
    assert compile_cache.cache_dir() is None
    assert compile_cache.enable() is None  # and enable() then leaves JAX's settings alone


def test_the_suite_compiles_into_one_shared_folder():
    """conftest points every worker (and the commands the tests start) at one folder of this run."""
    import jax

    folder = compile_cache.cache_dir()
    if folder is None:
        pytest.skip("the user switched the cache off for this run (JAXDEM_COMPILATION_CACHE)")
    assert folder is not None and jax.config.jax_compilation_cache_dir == str(folder)
