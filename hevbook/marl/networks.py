"""The networks that read grid observations, shared by MA-POCA and the PPO baseline.

As in ML-Agents (:ref:`design notes <design-ma-poca>`): a grid encoder of two convolutions (16
filters 8 x 8 stride 4, then 32
filters 4 x 4 stride 2) and a dense layer, then an MLP. Both trainers build their encoders from
:class:`GridEncoder` with the same sizes, so a comparison of the trainers compares the
algorithms, not the networks.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

#: the stock grid encoder: (filters, kernel, stride) per convolution.
DEFAULT_CONV = ((16, 8, 4), (32, 4, 2))


def conv_output_size(size: int, kernel: int, stride: int) -> int:
    """Cells along one side after a valid (unpadded) convolution.

    Args:
        size: cells along the side of the input.
        kernel: kernel size.
        stride: stride.

    Returns:
        ``(size - kernel) // stride + 1``, which is < 1 when the kernel does not fit.
    """
    return (size - kernel) // stride + 1


class GridEncoder(nn.Module):
    """Convolutions over a ``(channels, rows, cols)`` grid, flattened, then a dense layer.

    Args:
        obs_shape: ``(channels, rows, cols)`` of one observation.
        hidden: width of the output (the dense layer).
        conv: ``(filters, kernel, stride)`` per convolution, ReLU after each.

    Raises:
        ValueError: a shape that is not three positive sizes, or a grid too small for the
            convolutions.

    Attributes:
        out_features: ``hidden``.
    """

    def __init__(self, obs_shape: Sequence[int], hidden: int = 256,
                 conv: Sequence[Sequence[int]] = DEFAULT_CONV):
        super().__init__()
        obs_shape = tuple(int(s) for s in obs_shape)
        if len(obs_shape) != 3 or min(obs_shape) < 1:
            raise ValueError(f"obs_shape must be (channels, rows, cols) of positive sizes, "
                             f"got {obs_shape}")
        if hidden < 1:
            raise ValueError(f"hidden must be positive, got {hidden}")
        channels, rows, cols = obs_shape
        layers: list[nn.Module] = []
        for filters, kernel, stride in conv:
            rows_out = conv_output_size(rows, kernel, stride)
            cols_out = conv_output_size(cols, kernel, stride)
            if rows_out < 1 or cols_out < 1:
                raise ValueError(f"a {rows} x {cols} grid is too small for a {kernel} x {kernel} "
                                 f"convolution of stride {stride}; allowed: grids of at least "
                                 f"{kernel} cells a side at that layer, or other conv sizes")
            layers += [init_layer(nn.Conv2d(channels, filters, kernel, stride)), nn.ReLU()]
            channels, rows, cols = filters, rows_out, cols_out
        layers += [nn.Flatten(), init_layer(nn.Linear(channels * rows * cols, hidden)), nn.ReLU()]
        self.net = nn.Sequential(*layers)
        self.out_features = hidden

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Encode a batch.

        Args:
            obs: float ``(batch, channels, rows, cols)``.

        Returns:
            float ``(batch, hidden)``.
        """
        # channels-last convolutions run about twice as fast on CPU, backward pass included
        return self.net(obs.contiguous(memory_format=torch.channels_last))


def init_layer(layer: nn.Module, gain: float = 2 ** 0.5) -> nn.Module:
    """Orthogonal weights with ``gain``, zero bias (the usual PPO initialisation).

    PyTorch's default initialisation shrinks activations layer by layer; through the five
    layers of encoder and MLP the features end up so small that the policy's logits hardly
    move with each update. Orthogonal weights with gain sqrt 2 keep ReLU activations at the
    scale of the input.

    Args:
        layer: a ``Linear`` or ``Conv2d``.
        gain: the orthogonal gain (sqrt 2 for ReLU layers; small for a policy head).

    Returns:
        The same layer.
    """
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


def mlp(in_features: int, hidden: int, layers: int) -> nn.Sequential:
    """``layers`` dense layers of width ``hidden``, ReLU after each.

    Args:
        in_features: input width.
        hidden: width of every layer.
        layers: how many layers (0 gives the identity).

    Returns:
        The ``nn.Sequential``.
    """
    mods: list[nn.Module] = []
    for _ in range(layers):
        mods += [init_layer(nn.Linear(in_features, hidden)), nn.ReLU()]
        in_features = hidden
    return nn.Sequential(*mods)


def action_branches(space) -> tuple[int, ...]:
    """The sizes of the categorical branches of a ``Discrete`` or ``MultiDiscrete`` space.

    Args:
        space: a gymnasium ``Discrete`` or ``MultiDiscrete`` space.

    Returns:
        ``(n,)`` for ``Discrete(n)``, ``tuple(nvec)`` for ``MultiDiscrete``.

    Raises:
        ValueError: for any other space.
    """
    from gymnasium import spaces

    if isinstance(space, spaces.Discrete):
        return (int(space.n),)
    if isinstance(space, spaces.MultiDiscrete) and space.nvec.ndim == 1:
        return tuple(int(n) for n in space.nvec)
    raise ValueError(f"action space {space} is not supported; allowed: Discrete or 1-d "
                     f"MultiDiscrete")
