"""The networks' shape, without torch: the hidden layers (``NetConfig``), the names and shapes of
an MLP's parameters as torch's ``state_dict`` spells them, and the MLP's forward pass in numpy.

Learning builds these networks in torch (``moddec.common.models.networks``); acting runs them in
numpy (``moddec.common.models.acting``), so an actor never imports torch (about 2 s of an actor's
start). Both sides take the layout from here, and a test checks that they agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MASKED_LOGIT = -1e9  # a masked decision gets this logit: probability 0, never sampled
LOG_STD_RANGE = (-3.0, 0.0)
"""The end-to-end policy's log-std stays within this range (a std above 1 only explores beyond the
[-1, 1] the environment clips controls to: the entropy bonus would otherwise grow it without bound)."""

ACTIVATIONS = {"relu": lambda x: np.maximum(x, 0.0), "tanh": np.tanh}


@dataclass(frozen=True)
class NetConfig:
    hidden: tuple[int, ...] = (32, 32)
    activation: str = "relu"   # a name in ACTIVATIONS


def mlp_shapes(inputs: int, outputs: int, cfg: NetConfig, prefix: str = "net") -> dict[str, tuple[int, ...]]:
    """The parameters of an MLP built as ``nn.Sequential(Linear, act, ..., Linear)``: layer ``i``
    of the sequence is ``{prefix}.{i}.weight`` (outputs × inputs) and ``{prefix}.{i}.bias``."""
    widths = [inputs, *cfg.hidden, outputs]
    shapes: dict[str, tuple[int, ...]] = {}
    for layer, (n_in, n_out) in enumerate(zip(widths, widths[1:])):
        shapes[f"{prefix}.{2 * layer}.weight"] = (n_out, n_in)
        shapes[f"{prefix}.{2 * layer}.bias"] = (n_out,)
    return shapes


def mlp_forward(params: dict[str, np.ndarray], x: np.ndarray, cfg: NetConfig, prefix: str = "net") -> np.ndarray:
    """The MLP's output for a batch ``x`` (B × inputs), in the parameters' precision."""
    act = ACTIVATIONS[cfg.activation]
    layers = len(cfg.hidden) + 1
    for layer in range(layers):
        x = x @ params[f"{prefix}.{2 * layer}.weight"].T + params[f"{prefix}.{2 * layer}.bias"]
        if layer < layers - 1:
            x = act(x)
    return x
