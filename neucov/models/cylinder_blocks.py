"""Cylinder3D's asymmetric sparse blocks (official network/segmentator_3d_asymm_spconv.py).

Every convolution is followed by LeakyReLU then BatchNorm (sigmoid after BatchNorm in the DDCM),
in the official order. Kernel names: "1x3" is (1, 3, 3), "3x1" is (3, 1, 3) along
(rho, phi, z); the asymmetric pairs strengthen the horizontal directions of a driving scene.
"""

from __future__ import annotations

from torch import nn

from neucov.models.sparse import SparseConv3d, SparseInverseConv3d, SparseTensor, SubMConv3d

K1X3 = (1, 3, 3)
K3X1 = (3, 1, 3)


class ConvActNorm(nn.Module):
    """Submanifold conv, then an activation and BatchNorm on the site features."""

    def __init__(self, in_channels: int, out_channels: int, kernel, sigmoid_last: bool = False):
        super().__init__()
        self.conv = SubMConv3d(in_channels, out_channels, kernel)
        self.bn = nn.BatchNorm1d(out_channels)
        # the DDCM applies BatchNorm first and the sigmoid gate last; the other blocks the reverse
        self.sigmoid_last = sigmoid_last
        self.act = nn.Sigmoid() if sigmoid_last else nn.LeakyReLU()

    def forward(self, x: SparseTensor) -> SparseTensor:
        f = self.conv(x)
        out = self.act(self.bn(f.features)) if self.sigmoid_last else self.bn(self.act(f.features))
        return f.replace_features(out)


class ResContextBlock(nn.Module):
    """Two asymmetric branches, (1x3 then 3x1) + (3x1 then 1x3), summed; sites unchanged."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.shortcut = nn.Sequential(
            ConvActNorm(in_channels, out_channels, K1X3),
            ConvActNorm(out_channels, out_channels, K3X1),
        )
        self.residual = nn.Sequential(
            ConvActNorm(in_channels, out_channels, K3X1),
            ConvActNorm(out_channels, out_channels, K1X3),
        )

    def forward(self, x: SparseTensor) -> SparseTensor:
        a, b = self.shortcut(x), self.residual(x)
        return b.replace_features(a.features + b.features)


class ResBlock(nn.Module):
    """Asymmetric residual block, then a strided 3x3x3 conv (stride 2, or (2, 2, 1) to keep z).

    Returns (down-sampled, before down-sampling); the strided conv's rulebook is stored under
    ``indice_key`` for the matching `UpBlock`.
    """

    def __init__(self, in_channels: int, out_channels: int, stride, indice_key: str):
        super().__init__()
        self.shortcut = nn.Sequential(
            ConvActNorm(in_channels, out_channels, K3X1),
            ConvActNorm(out_channels, out_channels, K1X3),
        )
        self.residual = nn.Sequential(
            ConvActNorm(in_channels, out_channels, K1X3),
            ConvActNorm(out_channels, out_channels, K3X1),
        )
        self.pool = SparseConv3d(
            out_channels, out_channels, 3, stride=stride, padding=1, indice_key=indice_key
        )

    def forward(self, x: SparseTensor) -> tuple[SparseTensor, SparseTensor]:
        a, b = self.shortcut(x), self.residual(x)
        merged = b.replace_features(a.features + b.features)
        return self.pool(merged), merged


class UpBlock(nn.Module):
    """3x3x3 conv, inverse conv back to the skip's sites, add the skip, 1x3, 3x1, 3x3x3 convs."""

    def __init__(self, in_channels: int, out_channels: int, up_key: str):
        super().__init__()
        self.trans = ConvActNorm(in_channels, out_channels, (3, 3, 3))
        self.up = SparseInverseConv3d(out_channels, out_channels, 3, indice_key=up_key)
        self.convs = nn.Sequential(
            ConvActNorm(out_channels, out_channels, K1X3),
            ConvActNorm(out_channels, out_channels, K3X1),
            ConvActNorm(out_channels, out_channels, (3, 3, 3)),
        )

    def forward(self, x: SparseTensor, skip: SparseTensor) -> SparseTensor:
        up = self.up(self.trans(x))
        return self.convs(up.replace_features(up.features + skip.features))


class ReconBlock(nn.Module):
    """Dimension-decomposition context module (DDCM): x * sum of three 1-D sigmoid gates."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.gates = nn.ModuleList(
            ConvActNorm(in_channels, out_channels, kernel, sigmoid_last=True)
            for kernel in ((3, 1, 1), (1, 3, 1), (1, 1, 3))
        )

    def forward(self, x: SparseTensor) -> SparseTensor:
        gate = sum(g(x).features for g in self.gates)
        return x.replace_features(gate * x.features)
