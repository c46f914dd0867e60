"""compile_function: the compiled library computes what CasADi's SX VM computes, is cached by
source, flags and (for a native build) the host CPU, and falls back to portable flags."""

from __future__ import annotations

import platform
import shutil

import casadi as ca
import numpy as np
import pytest

from deepleng_ctrl.model import compiled

pytestmark = pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None,
                                reason="no C compiler")


def _small_function(name="small"):
    x = ca.SX.sym("x", 3)
    y = ca.vertcat(ca.sin(x[0]) * x[1] + ca.sqrt(x[2] ** 2 + 1.0), x[0] * x[1] * x[2] + 0.1 * x[0])
    return ca.Function(name, [x], [y])


def test_compiled_equals_sx_and_is_cached(tmp_path):
    fun = _small_function()
    lib_fun = compiled.compile_function(fun, tmp_path)
    x = np.array([0.3, -1.2, 2.5])
    np.testing.assert_allclose(np.asarray(lib_fun(x)).ravel(), np.asarray(fun(x)).ravel(), rtol=1e-14, atol=1e-14)
    libs = sorted(tmp_path.glob("small_*.so"))
    assert len(libs) == 1
    mtime = libs[0].stat().st_mtime_ns
    compiled.compile_function(fun, tmp_path)  # the cached library is loaded, not rebuilt
    assert sorted(tmp_path.glob("small_*.so")) == libs and libs[0].stat().st_mtime_ns == mtime


def test_a_damaged_cached_library_is_built_again(tmp_path):
    fun = _small_function("damaged")
    compiled.compile_function(fun, tmp_path)
    (lib,) = tmp_path.glob("damaged_*.so")
    lib.write_bytes(b"\x7fELF not really a library")  # e.g. a truncated copy or another machine's
    lib_fun = compiled.compile_function(fun, tmp_path)
    x = np.array([0.3, -1.2, 2.5])
    np.testing.assert_allclose(np.asarray(lib_fun(x)).ravel(), np.asarray(fun(x)).ravel(), rtol=1e-14, atol=1e-14)
    assert [p.name for p in tmp_path.glob("damaged_*.so")] == [lib.name] and lib.stat().st_size > 1000


def test_every_build_is_keyed_by_the_architecture(monkeypatch):
    monkeypatch.delenv("DEEPLENG_CFLAGS", raising=False)
    monkeypatch.setattr(compiled.platform, "machine", lambda: "aarch64")
    (_, native), (_, portable) = compiled._flag_sets()
    assert native.endswith(compiled.host_fingerprint()) and portable.endswith("\naarch64")
    monkeypatch.setenv("DEEPLENG_CFLAGS", "-O1")
    assert compiled._flag_sets()[0][1].endswith("\naarch64")


def test_native_build_is_keyed_by_the_host_cpu(tmp_path, monkeypatch):
    fun = _small_function()
    compiled.compile_function(fun, tmp_path)
    monkeypatch.setattr(compiled, "host_fingerprint", lambda: "another CPU\nflags: none")
    compiled.compile_function(fun, tmp_path)
    assert len(list(tmp_path.glob("small_*.so"))) == 2


def test_rejected_native_flag_falls_back_to_portable(tmp_path, monkeypatch):
    monkeypatch.setattr(compiled, "_NATIVE_FLAGS", ("-mno-such-option-anywhere",))
    fun = _small_function("fallback")
    lib_fun = compiled.compile_function(fun, tmp_path)
    x = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(np.asarray(lib_fun(x)).ravel(), np.asarray(fun(x)).ravel(), rtol=1e-14)


def test_custom_flags_replace_the_defaults_and_errors_name_them(tmp_path, monkeypatch):
    monkeypatch.setenv("DEEPLENG_CFLAGS", "-O0")
    assert compiled._flag_sets() == [(("-O0", "-shared", "-fPIC"), "-O0 -shared -fPIC\n" + platform.machine())]
    compiled.compile_function(_small_function("custom"), tmp_path)
    monkeypatch.setenv("DEEPLENG_CFLAGS", "-mno-such-option-anywhere")
    with pytest.raises(RuntimeError, match="mno-such-option-anywhere"):
        compiled.compile_function(_small_function("custom_bad"), tmp_path)
    assert not list(tmp_path.glob("custom_bad_*"))  # nothing half-written left behind


def test_host_fingerprint_names_the_architecture():
    fp = compiled.host_fingerprint()
    assert isinstance(fp, str) and fp.splitlines()[0] != ""


def test_level_sets_the_flags_and_a_bad_level_is_refused(tmp_path, monkeypatch):
    monkeypatch.delenv("DEEPLENG_CFLAGS", raising=False)  # it would replace the level
    native, portable = compiled._flag_sets("-O2")
    assert native[0][0] == "-O2" and "-march=native" in native[0] and portable[0] == ("-O2", "-shared", "-fPIC")
    assert compiled._flag_sets()[1][0] == ("-O1", "-shared", "-fPIC")  # the default level
    fun = _small_function("levels")
    x = np.array([1.0, 2.0, 3.0])
    for level in ("-O1", "-O2"):  # two libraries: the level is part of the cache key
        lib_fun = compiled.compile_function(fun, tmp_path, level=level)
        np.testing.assert_allclose(np.asarray(lib_fun(x)).ravel(), np.asarray(fun(x)).ravel(), rtol=1e-14)
    assert len(list(tmp_path.glob("levels_*.so"))) == 2
    with pytest.raises(ValueError, match="level must be one of"):
        compiled.compile_function(fun, tmp_path, level="-O7")
