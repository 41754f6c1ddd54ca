"""Element functions compiled to C (:mod:`myocal.runtime.compiled`): the values of CasADi's own
virtual machine, one build per function reused from the cache, and a clean fall-back (the function
itself, nothing half-written) when compiling is off or fails."""

import casadi as ca
import numpy as np
import pytest

from myocal.runtime import compiled as cm

needs_compiler = pytest.mark.skipif(cm.compiler() is None, reason="no C compiler on this machine")


def _element(name="toy_element"):
    y, d = ca.SX.sym("y", 3), ca.SX.sym("d", 2)
    c = ca.vertcat(ca.sin(y[0]) * y[1] + d[0], ca.exp(y[2] * d[1]) - ca.sqrt(y[1] ** 2 + 1))
    return ca.Function(name, [y, d], [c, ca.hessian(ca.dot(c, d), y)[0]])


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("MYOCAL_CACHE", str(tmp_path))
    monkeypatch.delenv(cm.SWITCH, raising=False)
    monkeypatch.setattr(cm, "_FAILED", [])
    return tmp_path / "compiled"


@needs_compiler
def test_the_compiled_element_gives_the_interpreted_values_and_is_built_once(cache, monkeypatch):
    fn = _element()
    fast = cm.compiled(fn)
    assert fast.is_a("External") and not fn.is_a("External")
    assert len(list(cache.glob("toy_element_*.so"))) == 1
    rng = np.random.default_rng(0)
    Y, D = rng.normal(size=(3, 50)), rng.normal(size=(2, 50))
    for a, b in zip(fn.map(50)(Y, D), fast.map(50)(Y, D)):
        assert a.sparsity() == b.sparsity()
        np.testing.assert_array_equal(np.asarray(b.nz[:]), np.asarray(a.nz[:]))  # to the last bit
    assert np.abs(np.asarray(fn.map(50)(Y, D)[1].nz[:])).max() > 0.1  # not a comparison of zeros

    def no_build(*args):
        raise AssertionError("rebuilt a cached library")

    monkeypatch.setattr(cm, "_build", no_build)
    again = cm.compiled(_element())  # a new but identical function: its library is reused
    assert again.is_a("External")
    y = ca.SX.sym("y", 3)
    with pytest.raises(AssertionError, match="rebuilt"):
        cm.compiled(ca.Function("toy_element", [y, ca.SX.sym("d", 2)], [y * 2, y]))  # different code


def test_switched_off_the_function_is_evaluated_as_it_is(cache, monkeypatch):
    monkeypatch.setenv(cm.SWITCH, "0")
    fn = _element()
    assert cm.compiled(fn) is fn
    assert not cache.exists()


@needs_compiler
def test_a_failing_build_warns_once_and_leaves_no_library(cache, monkeypatch, recwarn):
    monkeypatch.setattr(cm, "FLAGS", ("-fPIC", "-shared", "--no-such-compiler-flag"))
    fn = _element()
    with pytest.warns(RuntimeWarning, match="could not compile toy_element"):
        assert cm.compiled(fn) is fn
    assert not any(cache.rglob("*.so")) and not any(p.is_dir() for p in cache.iterdir())
    recwarn.clear()
    other = _element("other_element")
    assert cm.compiled(other) is other and not cm.enabled()  # the rest of the process: interpreted, silently
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]


@needs_compiler
def test_a_damaged_cached_library_is_built_again(cache):
    fn = _element()
    cm.compiled(fn)
    (library,) = cache.glob("toy_element_*.so")
    library.write_bytes(b"")  # e.g. a power loss before the file reached the disk
    again = cm.compiled(_element())
    assert again.is_a("External") and library.stat().st_size > 0
    np.testing.assert_allclose(np.asarray(again(np.ones(3), np.ones(2))[0]), np.asarray(fn(np.ones(3), np.ones(2))[0]))


def test_the_cache_is_never_relative_to_the_working_folder(monkeypatch, tmp_path):
    monkeypatch.setenv("MYOCAL_CACHE", "relative/cache")
    monkeypatch.setenv("XDG_CACHE_HOME", "also/relative")
    monkeypatch.setenv("HOME", "~")  # what expanduser gives a user without a home
    folder = cm.cache_dir()
    assert folder.is_absolute() and folder.name == "compiled"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cm.cache_dir() == tmp_path / "myocal" / "compiled"
    monkeypatch.setenv("MYOCAL_CACHE", str(tmp_path / "mine"))
    assert cm.cache_dir() == tmp_path / "mine" / "compiled"


def test_an_unwritable_cache_is_reported_once_and_the_process_stays_interpreted(tmp_path, monkeypatch, recwarn):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("MYOCAL_CACHE", str(blocker))
    monkeypatch.delenv(cm.SWITCH, raising=False)
    monkeypatch.setattr(cm, "_FAILED", [])
    fn = _element()
    if cm.compiler() is None:
        assert cm.compiled(fn) is fn and not cm.usable()
        return
    with pytest.warns(cm.CompileWarning, match="compile cache .*a_file.* cannot be written.*MYOCAL_CACHE"):
        assert cm.compiled(fn) is fn
    recwarn.clear()
    assert cm.compiled(_element("another")) is not None and not cm.usable()
    assert not [w for w in recwarn if issubclass(w.category, cm.CompileWarning)]
