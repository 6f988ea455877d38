"""The compiled bias-and-ELU kernel of the planner's hidden layers, and the torch path it falls back to."""

import shutil

import pytest
import torch as th

from sb3_skills.skimo import native, world_model

needs_compiler = pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler (cc)")


@pytest.fixture
def fresh_kernel(tmp_path, monkeypatch):
    """bias_elu_kernel() built anew into an empty cache, its process-wide result restored afterwards."""
    monkeypatch.setenv("SB3_SKILLS_CACHE", str(tmp_path))
    native.bias_elu_kernel.cache_clear()
    yield native.bias_elu_kernel
    native.bias_elu_kernel.cache_clear()


@needs_compiler
def test_kernel_is_elu_of_x_plus_bias_to_float32_rounding(fresh_kernel, tmp_path):
    kernel = fresh_kernel()
    assert kernel is not None and len(list(tmp_path.glob("bias_elu-*.so"))) == 1
    x = th.linspace(-40.0, 8.0, 4099).repeat(3, 1)  # rows of a width that is no multiple of a vector
    bias = th.randn(3, 1, generator=th.Generator().manual_seed(0))
    actual = x.clone()
    kernel(actual, bias)
    exact = th.nn.functional.elu((x + bias).double()).float()
    assert (actual - exact).abs().max() <= 2e-7
    assert th.equal(actual[(x + bias) > 0], (x + bias)[(x + bias) > 0])  # the identity side exactly
    special = th.tensor([[0.0, -0.0, 1e-30, -1e-30, -17.3, -20.0, -21.0, float("inf"), -float("inf")]])
    special = th.cat([special, th.tensor([[float("nan")]])], 1)
    expected, actual = th.nn.functional.elu(special), special.clone()
    kernel(actual, th.zeros(1, 1))
    th.testing.assert_close(actual, expected, rtol=0.0, atol=2e-7, equal_nan=True)  # NaN stays visible


@needs_compiler
def test_a_built_kernel_is_reused_and_not_recompiled(fresh_kernel, tmp_path):
    fresh_kernel()
    (library,) = tmp_path.glob("bias_elu-*.so")
    stamp = library.stat().st_mtime_ns
    native.bias_elu_kernel.cache_clear()
    assert fresh_kernel() is not None and library.stat().st_mtime_ns == stamp
    assert not list(tmp_path.glob("*.partial"))


def test_without_a_working_compiler_the_torch_path_is_used_with_one_warning(fresh_kernel, monkeypatch):
    monkeypatch.setenv("CC", "no-such-compiler-here")
    with pytest.warns(UserWarning, match="no C compiler found"):
        assert fresh_kernel() is None
    native.bias_elu_kernel.cache_clear()
    monkeypatch.setenv("CC", "false")  # found, but fails
    with pytest.warns(UserWarning, match="could not build the planner's bias-and-ELU kernel"):
        assert fresh_kernel() is None


def test_sb3_skills_native_0_turns_the_kernel_off(fresh_kernel, monkeypatch, recwarn):
    monkeypatch.setenv("SB3_SKILLS_NATIVE", "0")
    assert fresh_kernel() is None and not recwarn.list


def test_a_hidden_layer_is_elu_of_w_x_plus_b_on_both_paths(bias_elu_calls):
    generator = th.Generator().manual_seed(1)
    weight, bias = th.randn(128, 138, generator=generator), th.randn(128, 1, generator=generator)
    x = th.randn(138, 37, generator=generator)
    expected = th.nn.functional.elu(weight @ x + bias)
    out, scratch = th.empty(128, 37), th.empty(128, 37)
    assert world_model.linear_elu_(weight, bias, x, out, scratch) is out
    th.testing.assert_close(out, expected, rtol=1e-5, atol=1e-5)
    assert bias_elu_calls == [(128, 37)]
    with native.torch_path():
        assert native.active_kernel() is None
        th.testing.assert_close(world_model.linear_elu_(weight, bias, x, out, scratch), expected)
    # a bias the kernel cannot read as one value per row (here one for all) takes the torch path
    th.testing.assert_close(
        world_model.linear_elu_(weight, bias[:1], x, out, scratch),
        th.nn.functional.elu(weight @ x + bias[:1]),
    )
    assert bias_elu_calls == [(128, 37)]
