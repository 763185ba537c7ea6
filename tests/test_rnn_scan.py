"""The GRU and LSTM scans' hand-written backward passes against finite differences (float64), with resets:
gradients of the inputs, the initial state and every weight; for both the NumPy loops and the C loops
(:mod:`dpfrl.perf.native`, where a C compiler is at hand), and the two against each other in float32."""

import pytest
import torch
from torch import nn

from dpfrl.networks.rnn_scan import gru_scan, lstm_scan, native_scan_available
from dpfrl.perf import native

LOOPS = [False, pytest.param(True, marks=pytest.mark.skipif(not native_scan_available(), reason="no C compiler"))]


def _inputs(t_len=5, b=3, d=3, h=4):
    torch.manual_seed(1)
    x = torch.randn(t_len, b, d, dtype=torch.float64, requires_grad=True)
    h0 = torch.randn(b, h, dtype=torch.float64, requires_grad=True)
    c0 = torch.randn(b, h, dtype=torch.float64, requires_grad=True)
    keep = torch.ones(t_len, b, dtype=torch.float64)
    keep[2, 0] = keep[4, 2] = keep[0, 1] = 0.0
    return x, h0, c0, keep


def _with_weights(cell: nn.Module, weights) -> nn.Module:
    """A twin of ``cell`` whose parameters are the tensors ``weights`` (so gradcheck can vary them)."""
    twin = type(cell)(cell.input_size, cell.hidden_size).double()
    for name, w in zip(("weight_ih", "weight_hh", "bias_ih", "bias_hh"), weights, strict=True):
        delattr(twin, name)
        setattr(twin, name, w)
    return twin


@pytest.mark.parametrize("native", LOOPS)
def test_gru_scan_input_and_state_gradients(native):
    x, h0, _, keep = _inputs()
    cell = nn.GRUCell(3, 4).double()
    assert torch.autograd.gradcheck(lambda x, h0: gru_scan(cell, x, h0, keep, native=native), (x, h0))


@pytest.mark.parametrize("native", LOOPS)
def test_lstm_scan_input_and_state_gradients(native):
    x, h0, c0, keep = _inputs()
    cell = nn.LSTMCell(3, 4).double()
    assert torch.autograd.gradcheck(lambda x, h0, c0: lstm_scan(cell, x, h0, c0, keep, native=native), (x, h0, c0))


@pytest.mark.parametrize("native", LOOPS)
@pytest.mark.parametrize("kind", ["gru", "lstm"])
def test_scan_weight_gradients(kind, native):
    x, h0, c0, keep = _inputs()
    x, h0, c0 = x.detach(), h0.detach(), c0.detach()
    cell = (nn.GRUCell(3, 4) if kind == "gru" else nn.LSTMCell(3, 4)).double()

    def fn(*weights):
        twin = _with_weights(cell, weights)
        return gru_scan(twin, x, h0, keep, native=native) if kind == "gru" else lstm_scan(twin, x, h0, c0, keep, native=native)

    assert torch.autograd.gradcheck(fn, tuple(p.detach().clone().requires_grad_() for p in cell.parameters()))


def test_scan_refuses_tensors_off_the_cpu():
    cell = nn.GRUCell(3, 4, device="meta")
    x, h0, keep = torch.zeros(2, 1, 3, device="meta"), torch.zeros(1, 4, device="meta"), torch.ones(2, 1, device="meta")
    with pytest.raises(ValueError, match="runs on a CPU, not meta; use fused_rnn"):
        gru_scan(cell, x, h0, keep)


@pytest.mark.skipif(not native_scan_available(), reason="no C compiler")
@pytest.mark.parametrize("kind", ["gru", "lstm"])
def test_c_loops_match_the_numpy_loops_in_float32(kind):
    """Outputs and every gradient, with resets in several envs, over a 64-unit cell (the C loops' own matmul and
    exp sum in another order than torch's and NumPy's: agreement to float32 rounding)."""
    torch.manual_seed(3)
    cell = nn.GRUCell(10, 64) if kind == "gru" else nn.LSTMCell(10, 64)
    x, h0, c0 = torch.randn(16, 6, 10, requires_grad=True), torch.randn(6, 64), torch.randn(6, 64)
    h0.requires_grad_(), c0.requires_grad_()
    keep = (torch.rand(16, 6) > 0.2).float()
    results = []
    for loops_in_c in (False, True):
        out = (gru_scan(cell, x, h0, keep, native=loops_in_c),) if kind == "gru" else \
            lstm_scan(cell, x, h0, c0, keep, native=loops_in_c)
        weights = [torch.linspace(-1, 1, o.numel()).view_as(o) for o in out]
        inputs = [x, h0, *([c0] if kind == "lstm" else []), *cell.parameters()]
        grads = torch.autograd.grad(sum((o * w).sum() for o, w in zip(out, weights, strict=True)), inputs)
        results.append([o.detach() for o in out] + list(grads))
    for a, b in zip(*results, strict=True):
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5)


def test_without_a_compiler_the_scan_keeps_its_numpy_loops(monkeypatch):
    monkeypatch.setattr(native, "_compiler", lambda: None)
    native.rnn_kernels.cache_clear()
    try:
        assert native.rnn_kernels() is None and not native_scan_available()
        x, h0, _, keep = _inputs()
        cell = nn.GRUCell(3, 4).double()
        assert gru_scan(cell, x, h0, keep).shape == (5, 3, 4)  # the NumPy loops
        with pytest.raises(RuntimeError, match="needs a C compiler"):
            gru_scan(cell, x, h0, keep, native=True)
    finally:
        native.rnn_kernels.cache_clear()


def test_dpfrl_native_0_turns_the_c_loops_off(monkeypatch):
    monkeypatch.setenv("DPFRL_NATIVE", "0")
    native.rnn_kernels.cache_clear()
    try:
        assert native.rnn_kernels() is None
    finally:
        native.rnn_kernels.cache_clear()


@pytest.mark.skipif(native._compiler() is None, reason="no C compiler")
def test_the_build_is_cached_by_source_and_machine(tmp_path, monkeypatch):
    monkeypatch.setenv("DPFRL_CACHE_DIR", str(tmp_path))
    first = native._build(native._compiler())
    assert first is not None and first.parent == tmp_path and first.name.startswith("rnn_kernels-")
    assert native._build(native._compiler()) == first and len(list(tmp_path.iterdir())) == 1
    monkeypatch.setattr(native, "_cpu_signature", lambda: "another CPU")
    assert native._build(native._compiler()) != first


def test_a_failed_build_leaves_nothing_behind(tmp_path, monkeypatch):
    monkeypatch.setenv("DPFRL_CACHE_DIR", str(tmp_path))
    assert native._build("false") is None  # a "compiler" that fails
    assert list(tmp_path.iterdir()) == []
