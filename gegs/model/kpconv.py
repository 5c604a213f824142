"""KPConv-FPN backbone in pure PyTorch (no compiled extension, any torch device).

The geometric encoder of the pipeline (paper Sec. 3, Fig. 2: P -> P~ -> P^) follows GeoTransformer's
3DMatch backbone, which is KPConv (Thomas et al., ICCV 2019, rigid kernel points with linear influence)
arranged as a feature pyramid (Lin et al., FPN):

- a pyramid of clouds: level 0 is the input (voxel v), level l a voxel-mean grid subsample at v * 2**l,
  and the last level the superpoints; every level carries padded radius-neighbour indices within the
  level, into the finer level (strided convolution and pooling) and the nearest coarser point (decoder);
- an encoder of residual KPConv blocks per level, a strided block between levels;
- a decoder that upsamples (nearest coarser point), concatenates the encoder's skip features and mixes
  them with a unary (per-point linear) layer, from the last level back to level 1: GeoTransformer
  matches superpoints at the last level and points at the second level (its fine matching runs there).

Neighbour lists are built once with SciPy (:func:`build_pyramid`) and are the only graph the network
sees, so the forward pass is a handful of gathers and matrix products. Padding uses the sentinel index
``N`` (the support size): each module appends one row (zeros for sums, ``-inf`` for max-pooling, a far
point for positions) before gathering, so padded slots contribute nothing.

Shapes: ``N_q`` query points, ``N_s`` support points, ``H`` neighbours per query, ``K`` kernel points,
``C`` channels.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from gegs.model.kpconv_pyramid import Pyramid, build_pyramid, radius_neighbors  # noqa: F401  (the graph)

# KPConv places the outer kernel points at about 2/3 of the kernel radius, so their influence zones
# (extent sigma) cover the neighbourhood without reaching far outside it.
KERNEL_RATIO = 0.66
# GeoTransformer normalizes with 32 groups; narrower layers use the largest divisor of their width.
NORM_GROUPS = 32
LEAKY_SLOPE = 0.1
# Position of the padding sentinel: far enough that no kernel point has influence on it.
FAR = 1e6




@functools.cache
def kernel_points(num: int) -> np.ndarray:
    """A fixed, well-spread set of ``num`` kernel points in the unit ball, the first at the centre.

    KPConv's disposition: points repel each other (1/r potential, the centre fixed and repelling too)
    under a harmonic pull toward the centre, and the result is scaled so the non-centre points lie on
    average at ``KERNEL_RATIO`` of the radius. K = 15 gives the centre and one shell of 14; larger K
    grows inner shells. Deterministic (Fibonacci-ball start, fixed step schedule) instead of KPConv's
    random restarts, so no kernel file is needed and every run gets the same kernel.

    Returns:
        (num, 3) float64, read-only (the array is cached).
    """
    if num < 1:
        raise ValueError(f"kernel size must be >= 1, got {num}")
    if num == 1:
        out = np.zeros((1, 3))
        out.setflags(write=False)
        return out
    n = num - 1
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    angle = np.pi * (3 - 5**0.5) * i  # golden angle
    rho = np.sqrt(1 - z**2)
    p = np.stack([rho * np.cos(angle), rho * np.sin(angle), z], 1) * np.cbrt(i / n)[:, None]
    step, attract = 0.01, 10.0
    for _ in range(2000):
        everyone = np.concatenate([np.zeros((1, 3)), p])
        diff = p[:, None] - everyone[None]  # (n, n + 1, 3)
        dist = np.linalg.norm(diff, axis=-1)
        dist[np.arange(n), np.arange(n) + 1] = np.inf  # no self-repulsion
        grad = -(diff / dist[..., None] ** 3).sum(1) + attract * p
        size = np.linalg.norm(grad, axis=1, keepdims=True)
        p = p - step * grad * np.minimum(1.0, 1.0 / np.maximum(size, 1e-12))
        step *= 0.999
    p *= KERNEL_RATIO / np.linalg.norm(p, axis=1).mean()
    out = np.concatenate([np.zeros((1, 3)), p])
    out.setflags(write=False)
    return out


def pad_gather(x: torch.Tensor, index: torch.Tensor, pad: float = 0.0) -> torch.Tensor:
    """Rows of ``x`` at ``index`` with the sentinel ``len(x)`` reading a row filled with ``pad``.

    Args:
        x: (N, C). index: (M, H) int64 in [0, N]. pad: value of the sentinel row.
    Returns:
        (M, H, C).
    """
    padded = torch.cat([x, x.new_full((1, x.shape[1]), pad)], 0)
    # index_select (backward: index_add) is several times faster on CPU than advanced indexing
    return padded.index_select(0, index.reshape(-1)).reshape(*index.shape, x.shape[1])


def max_pool(feats: torch.Tensor, neighbors: torch.Tensor) -> torch.Tensor:
    """Channel-wise max over each query's neighbours (the strided block's shortcut).

    Args:
        feats: (N_s, C). neighbors: (N_q, H) into feats, padded with N_s.
    Returns:
        (N_q, C); a row whose neighbours are all padding is zero.
    """
    pooled = pad_gather(feats, neighbors, float("-inf")).max(1).values
    empty = (neighbors >= len(feats)).all(1, keepdim=True)
    return pooled.masked_fill(empty, 0.0)


def nearest_upsample(feats: torch.Tensor, upsampling: torch.Tensor) -> torch.Tensor:
    """Each fine point takes the features of its nearest coarse point (GeoTransformer's decoder).

    Args:
        feats: (N_{l+1}, C). upsampling: (N_l, k) into feats, nearest first (padding reads zeros).
    Returns:
        (N_l, C).
    """
    return pad_gather(feats, upsampling[:, :1])[:, 0]


# ---------------------------------------------------------------------------------------- modules


class KPConv(nn.Module):
    """Rigid kernel point convolution with linear influence (Thomas et al. 2019).

    For a query x with support neighbours y_j carrying features f_j:
    ``out(x) = 1/|N(x)| * sum_j sum_k h(y_j - x - k) f_j W_k`` with ``h(d) = relu(1 - |d| / sigma)`` and
    k the kernel points scaled by ``radius``. Dividing by the neighbour count follows GeoTransformer
    (which counts neighbours with non-zero features; here: the indices that are not padding): it keeps
    the response comparable between sparse and dense regions. No bias: a normalization layer follows
    in every block. The kernel is fixed in the cloud's frame, so the features are not rotation
    invariant (GeoTransformer trains with random rotations); only the neighbourhoods are.
    (N_q, C_in) features gathered over neighbours -> (N_q, C_out).
    """

    def __init__(self, in_dim: int, out_dim: int, kernel_size: int, radius: float, sigma: float) -> None:
        super().__init__()
        self.in_dim, self.out_dim, self.sigma = in_dim, out_dim, float(sigma)
        self.register_buffer("kernel", torch.from_numpy(kernel_points(kernel_size) * radius).float())
        self.weight = nn.Parameter(torch.empty(kernel_size, in_dim, out_dim))
        bound = 1.0 / math.sqrt(kernel_size * in_dim)  # nn.Linear's default over the K * C_in inputs
        nn.init.uniform_(self.weight, -bound, bound)

    def influence(
        self, q_points: torch.Tensor, s_points: torch.Tensor, neighbors: torch.Tensor
    ) -> torch.Tensor:
        """(N_q, 3), (N_s, 3), (N_q, H) -> (N_q, H, K) linear kernel weights; padding slots get 0.

        |y - x - k|^2 is expanded as |y - x|^2 - 2 (y - x).k + |k|^2, a matrix product instead of an
        (N_q, H, K, 3) difference tensor (the largest temporary of the forward pass otherwise).
        """
        rel = pad_gather(s_points, neighbors, FAR) - q_points[:, None]  # (N_q, H, 3)
        sq = rel.square().sum(-1, keepdim=True) - 2.0 * rel @ self.kernel.t() + self.kernel.square().sum(-1)
        dist = sq.clamp(min=0.0).sqrt()  # (N_q, H, K)
        return torch.clamp(1.0 - dist / self.sigma, min=0.0)

    def forward(
        self,
        feats: torch.Tensor,
        q_points: torch.Tensor,
        s_points: torch.Tensor,
        neighbors: torch.Tensor,
        influence: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """feats (N_s, C_in), q_points (N_q, 3), s_points (N_s, 3), neighbors (N_q, H) -> (N_q, C_out).

        ``influence`` (N_q, H, K): :meth:`influence` of these points, when already computed by a block
        with the same kernel and neighbourhood.
        """
        weights = self.influence(q_points, s_points, neighbors) if influence is None else influence
        gathered = pad_gather(feats, neighbors)  # (N_q, H, C_in)
        per_kernel = torch.einsum("qhk,qhc->qkc", weights, gathered)  # (N_q, K, C_in)
        out = per_kernel.reshape(len(q_points), -1) @ self.weight.reshape(-1, self.out_dim)
        count = (neighbors < len(s_points)).sum(1, keepdim=True).clamp(min=1)
        return out / count


class CloudGroupNorm(nn.Module):
    """GroupNorm with statistics over all points of the cloud (GeoTransformer's normalization).

    The (N, C) features are read as one sample of C channels and N positions, so it works for a single
    cloud (batch size 1), unlike BatchNorm, and is independent of how many clouds are processed.
    (N, C) -> (N, C).
    """

    def __init__(self, channels: int, groups: int = NORM_GROUPS) -> None:
        super().__init__()
        self.norm = nn.GroupNorm(math.gcd(groups, channels), channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(x.t()[None])[0].t()


class UnaryBlock(nn.Module):
    """Per-point linear -> CloudGroupNorm -> (LeakyReLU 0.1). (N, C_in) -> (N, C_out).

    The linear layer has no bias since the normalization removes it.
    """

    def __init__(self, in_dim: int, out_dim: int, relu: bool = True) -> None:
        super().__init__()
        self.linear = nn.Linear(in_dim, out_dim, bias=False)
        self.norm = CloudGroupNorm(out_dim)
        self.relu = relu

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.norm(self.linear(x))
        return F.leaky_relu(x, LEAKY_SLOPE) if self.relu else x


class ConvBlock(nn.Module):
    """KPConv -> CloudGroupNorm -> LeakyReLU: the first layer, lifting the raw input features.

    (N_s, C_in) -> (N_q, C_out).
    """

    def __init__(self, in_dim: int, out_dim: int, kernel_size: int, radius: float, sigma: float) -> None:
        super().__init__()
        self.conv = KPConv(in_dim, out_dim, kernel_size, radius, sigma)
        self.norm = CloudGroupNorm(out_dim)

    def forward(
        self,
        feats: torch.Tensor,
        q_points: torch.Tensor,
        s_points: torch.Tensor,
        neighbors: torch.Tensor,
        influence: torch.Tensor | None = None,
    ) -> torch.Tensor:
        x = self.conv(feats, q_points, s_points, neighbors, influence)
        return F.leaky_relu(self.norm(x), LEAKY_SLOPE)


class ResidualBlock(nn.Module):
    """KPConv bottleneck with a residual shortcut (KPConv's "resnetb" block, as in GeoTransformer).

    unary (C_in -> C_out/4) -> KPConv -> norm -> LeakyReLU -> unary (-> C_out, no activation), plus the
    shortcut (a unary when the width changes), then LeakyReLU. The strided variant convolves level-(l+1)
    queries over their level-l neighbours (``Pyramid.subsampling[l]``) and max-pools the shortcut over
    the same neighbours. (N_s, C_in) -> (N_q, C_out); N_q == N_s unless strided.
    """

    def __init__(
        self, in_dim: int, out_dim: int, kernel_size: int, radius: float, sigma: float, strided: bool = False
    ) -> None:
        super().__init__()
        mid = max(1, out_dim // 4)
        self.strided = strided
        self.reduce = UnaryBlock(in_dim, mid) if in_dim != mid else nn.Identity()
        self.conv = KPConv(mid, mid, kernel_size, radius, sigma)
        self.norm = CloudGroupNorm(mid)
        self.expand = UnaryBlock(mid, out_dim, relu=False)
        self.shortcut = UnaryBlock(in_dim, out_dim, relu=False) if in_dim != out_dim else nn.Identity()

    def forward(
        self,
        feats: torch.Tensor,
        q_points: torch.Tensor,
        s_points: torch.Tensor,
        neighbors: torch.Tensor,
        influence: torch.Tensor | None = None,
    ) -> torch.Tensor:
        x = self.reduce(feats)
        x = F.leaky_relu(self.norm(self.conv(x, q_points, s_points, neighbors, influence)), LEAKY_SLOPE)
        x = self.expand(x)
        skip = max_pool(feats, neighbors) if self.strided else feats
        return F.leaky_relu(x + self.shortcut(skip), LEAKY_SLOPE)


class EncoderStage(nn.Module):
    """The encoder at one level: an optional strided block from the finer level, then blocks within it.

    The blocks within the level share its neighbourhood and kernel (radius, extent), so the kernel
    influence is computed once per level and reused (it is the largest tensor kept for backward).
    (N_{l-1}, C_in) (or (N_0, C_in) at level 0) -> (N_l, C_out).
    """

    def __init__(
        self, level: int, down: ResidualBlock | None, blocks: list[ConvBlock | ResidualBlock]
    ) -> None:
        super().__init__()
        first = blocks[0].conv
        if any(b.conv.sigma != first.sigma or not torch.equal(b.conv.kernel, first.kernel) for b in blocks):
            raise ValueError("the blocks of one encoder stage must share one kernel")
        self.level = level
        self.down = down
        self.blocks = nn.ModuleList(blocks)

    def forward(self, feats: torch.Tensor, pyr: Pyramid) -> torch.Tensor:
        points = pyr.points[self.level]
        if self.down is not None:
            feats = self.down(feats, points, pyr.points[self.level - 1], pyr.subsampling[self.level - 1])
        neighbors = pyr.neighbors[self.level]
        influence = self.blocks[0].conv.influence(points, points, neighbors)
        for block in self.blocks:
            feats = block(feats, points, points, neighbors, influence)
        return feats


class DecoderStage(nn.Module):
    """FPN step from level l+1 to level l: nearest upsampling, concatenation with the level-l encoder
    features, a unary layer. The last step (level 1) is a plain linear layer with bias, as
    GeoTransformer's last decoder layer, so the output features are not normalized or clipped.

    (N_{l+1}, C_coarse), (N_l, C_skip) -> (N_l, C_out).
    """

    def __init__(self, level: int, coarse_dim: int, skip_dim: int, out_dim: int, last: bool) -> None:
        super().__init__()
        self.level = level
        in_dim = coarse_dim + skip_dim
        self.mix = nn.Linear(in_dim, out_dim) if last else UnaryBlock(in_dim, out_dim)

    def forward(self, coarse: torch.Tensor, skip: torch.Tensor, pyr: Pyramid) -> torch.Tensor:
        up = nearest_upsample(coarse, pyr.upsampling[self.level])
        return self.mix(torch.cat([up, skip], 1))


class KPConvFPN(nn.Module):
    """GeoTransformer's 3DMatch KPConv-FPN: point features at level 1, superpoint features at the last.

    Widths: level l's encoder outputs ``init_dim * 2**(l + 1)`` channels (64, 128, 256, 512 with the
    defaults). Level 0: a KPConv block (in_dim -> init_dim) and a residual block; each further level:
    a strided residual block (kernel of the finer level) and two residual blocks at the level's radius.
    KPConv radius and influence extent at level l are ``radius * voxel * 2**l`` and
    ``sigma * voxel * 2**l``; build the pyramid with the same ``voxel`` and ``radius``.
    The superpoint features are the last encoder features through a linear projection; the point
    features come from the decoder (last level back to level 1) and sit at ``pyr.points[1]``.
    """

    def __init__(
        self,
        in_dim: int = 1,
        init_dim: int = 32,
        point_dim: int = 64,
        superpoint_dim: int = 128,
        kernel_size: int = 15,
        num_stages: int = 4,
        voxel: float = 0.05,
        radius: float = 2.5,
        sigma: float = 2.0,
    ) -> None:
        super().__init__()
        if num_stages < 2:
            raise ValueError(f"num_stages must be >= 2, got {num_stages}")
        self.in_dim, self.num_stages = in_dim, num_stages
        dims = [init_dim * 2 ** (level + 1) for level in range(num_stages)]

        def kernel(level: int) -> tuple[int, float, float]:
            scale = voxel * 2**level
            return kernel_size, radius * scale, sigma * scale

        stages = [
            EncoderStage(
                0,
                None,
                [ConvBlock(in_dim, init_dim, *kernel(0)), ResidualBlock(init_dim, dims[0], *kernel(0))],
            )
        ]
        for level in range(1, num_stages):
            c_in, c_out = dims[level - 1], dims[level]
            down = ResidualBlock(c_in, c_in, *kernel(level - 1), strided=True)
            blocks = [ResidualBlock(c_in, c_out, *kernel(level)), ResidualBlock(c_out, c_out, *kernel(level))]
            stages.append(EncoderStage(level, down, blocks))
        self.encoder = nn.ModuleList(stages)

        decoders, coarse_dim = [], dims[-1]
        for level in range(num_stages - 2, 0, -1):
            last = level == 1
            out_dim = point_dim if last else dims[level]
            decoders.append(DecoderStage(level, coarse_dim, dims[level], out_dim, last))
            coarse_dim = out_dim
        self.decoder = nn.ModuleList(decoders)
        # with two stages level 1 is the last level: no decoder, a linear head on its encoder features
        self.point_head = nn.Linear(dims[1], point_dim) if num_stages == 2 else nn.Identity()
        self.superpoint_head = nn.Linear(dims[-1], superpoint_dim)

    def forward(self, pyr: Pyramid, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """feats (N_0, in_dim) -> ((N_1, point_dim), (K, superpoint_dim)).

        The point features sit at ``pyr.points[1]``, the superpoint features at ``pyr.points[-1]``.
        """
        if pyr.num_levels != self.num_stages:
            raise ValueError(f"pyramid has {pyr.num_levels} levels, the network {self.num_stages} stages")
        if feats.shape != (len(pyr.points[0]), self.in_dim):
            raise ValueError(f"feats must be ({len(pyr.points[0])}, {self.in_dim}), got {tuple(feats.shape)}")
        skips = []
        x = feats
        for stage in self.encoder:
            x = stage(x, pyr)
            skips.append(x)
        for stage in self.decoder:
            x = stage(x, skips[stage.level], pyr)
        return self.point_head(x), self.superpoint_head(skips[-1])
