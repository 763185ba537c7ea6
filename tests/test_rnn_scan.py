"""The GRU and LSTM scans' hand-written backward passes against finite differences (float64), with resets:
gradients of the inputs, the initial state and every weight."""

import pytest
import torch
from torch import nn

from dpfrl.networks.rnn_scan import gru_scan, lstm_scan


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


def test_gru_scan_input_and_state_gradients():
    x, h0, _, keep = _inputs()
    cell = nn.GRUCell(3, 4).double()
    assert torch.autograd.gradcheck(lambda x, h0: gru_scan(cell, x, h0, keep), (x, h0))


def test_lstm_scan_input_and_state_gradients():
    x, h0, c0, keep = _inputs()
    cell = nn.LSTMCell(3, 4).double()
    assert torch.autograd.gradcheck(lambda x, h0, c0: lstm_scan(cell, x, h0, c0, keep), (x, h0, c0))


@pytest.mark.parametrize("kind", ["gru", "lstm"])
def test_scan_weight_gradients(kind):
    x, h0, c0, keep = _inputs()
    x, h0, c0 = x.detach(), h0.detach(), c0.detach()
    cell = (nn.GRUCell(3, 4) if kind == "gru" else nn.LSTMCell(3, 4)).double()

    def fn(*weights):
        twin = _with_weights(cell, weights)
        return gru_scan(twin, x, h0, keep) if kind == "gru" else lstm_scan(twin, x, h0, c0, keep)

    assert torch.autograd.gradcheck(fn, tuple(p.detach().clone().requires_grad_() for p in cell.parameters()))


def test_scan_refuses_tensors_off_the_cpu():
    cell = nn.GRUCell(3, 4, device="meta")
    x, h0, keep = torch.zeros(2, 1, 3, device="meta"), torch.zeros(1, 4, device="meta"), torch.ones(2, 1, device="meta")
    with pytest.raises(ValueError, match="runs on a CPU, not meta; use fused_rnn"):
        gru_scan(cell, x, h0, keep)
