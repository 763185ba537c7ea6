"""The fused GRU / LSTM over a sequence with episode resets equals the step-by-step cell loop, values and gradients:
as a scan with its hand-written backward pass, and as torch's kernel over the segments on the padded path and on
the packed one (many short segments beside a long one)."""

import pytest
import torch
from torch import nn

from dpfrl.networks.fused_rnn import fused_rnn


def _loop(cell, x, state, starts):
    lstm = isinstance(cell, nn.LSTMCell)
    h, c = state if lstm else (state, None)
    outs = []
    for t in range(x.shape[0]):
        keep = (~starts[t]).to(x.dtype)[:, None]
        h = h * keep
        if lstm:
            h, c = cell(x[t], (h, c * keep))
        else:
            h = cell(x[t], h)
        outs.append(h)
    return torch.stack(outs), ((h, c) if lstm else h)


@pytest.mark.parametrize("method", ["scan", "kernel"])
@pytest.mark.parametrize("kind", ["gru", "lstm"])
@pytest.mark.parametrize("layout", ["padded", "packed", "no-resets", "all-resets"])
def test_fused_rnn_equals_the_cell_loop(kind, layout, method):
    torch.manual_seed(0)
    t_len, b, d, h = 12, 4, 3, 5
    cell = nn.GRUCell(d, h) if kind == "gru" else nn.LSTMCell(d, h)
    x = torch.randn(t_len, b, d, requires_grad=True)
    h0 = torch.randn(b, h, requires_grad=True)
    c0 = torch.randn(b, h, requires_grad=True)
    state = (h0, c0) if kind == "lstm" else h0
    starts = torch.zeros(t_len, b, dtype=torch.bool)
    if layout == "padded":
        starts[5, 1] = starts[9, 3] = starts[0, 2] = True
    elif layout == "packed":  # env 0 resets every step: 12 one-step segments beside three 12-step ones
        starts[:, 0] = True
    elif layout == "all-resets":
        starts[:] = True
    out, final = fused_rnn(cell, x, state, starts, method=method)
    ref, ref_final = _loop(cell, x, state, starts)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)
    for a, r in zip(final if kind == "lstm" else [final], ref_final if kind == "lstm" else [ref_final], strict=True):
        torch.testing.assert_close(a, r, rtol=1e-5, atol=1e-6)
    weights = [x, h0, *([c0] if kind == "lstm" else []), *cell.parameters()]
    probe = torch.linspace(-1, 1, h)

    def loss(seq, last):  # the outputs and, for an LSTM, the final cell state
        return (seq * probe).sum() + ((last[1] * probe.flip(0)).sum() if kind == "lstm" else 0.0)

    grads = torch.autograd.grad(loss(out, final), weights)
    ref_grads = torch.autograd.grad(loss(ref, ref_final), weights)
    for g, r in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(g, r, rtol=1e-5, atol=1e-6)


def test_fused_rnn_refuses_a_state_of_the_wrong_form():
    with pytest.raises(ValueError, match="an LSTM cell takes"):
        fused_rnn(nn.LSTMCell(3, 4), torch.zeros(2, 1, 3), torch.zeros(1, 4), torch.zeros(2, 1, dtype=torch.bool))


def test_fused_rnn_refuses_an_unknown_method():
    with pytest.raises(ValueError, match="'auto', 'scan' or 'kernel'"):
        fused_rnn(nn.GRUCell(3, 4), torch.zeros(2, 1, 3), torch.zeros(1, 4), torch.zeros(2, 1, dtype=torch.bool),
                  method="fast")
