"""Problem builders for the detr3d_ops tests: camera rigs, feature pyramids, points and feats layouts.

Independent of ``detr3d.datasets.rig`` on purpose: the nuScenes rig is rebuilt here from the calibration JSON
(lidar2img = K4 @ inv(cam2lidar), cam2lidar = inv(lidar2ego) @ cam2ego), so the op tests do not share a bug
with the package's loader. Everything is deterministic given a seed.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

# The packaged calibration file (data only: the rig is rebuilt below, not loaded by the package's code).
RIG_JSON = Path(__file__).resolve().parents[2] / "detr3d" / "datasets" / "nuscenes_rig_n015.json"
CAM_ORDER = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)
FULL_HW = (900, 1600)
PC_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
FPN_STRIDES = (8, 16, 32, 64)


# ---------------------------------------------------------------------------------------------------------
# Problems
# ---------------------------------------------------------------------------------------------------------
@dataclass
class Problem:
    """The public arguments of ``feature_sampling`` (points (B, Q, 3) or (B, Q, P, 3), weights 5-D or 6-D)."""

    feats: list[torch.Tensor]
    reference_points: torch.Tensor
    lidar2img: torch.Tensor
    image_size: tuple[float, float]
    pc_range: tuple[float, ...] | None = None
    weights: torch.Tensor | None = None
    eps: float = 1e-5

    def kwargs(self) -> dict:
        return {
            "feats": list(self.feats),
            "reference_points": self.reference_points,
            "lidar2img": self.lidar2img,
            "image_size": self.image_size,
            "pc_range": self.pc_range,
            "weights": self.weights,
            "eps": self.eps,
        }

    def raw_args(self) -> tuple:
        """Positional arguments of ``torch.ops.detr3d_ops.feature_sampling``: the points and weights in the form
        the problem holds them (the op takes (B, Q, 3) and (B, Q, P, 3) points, 5-D and 6-D weights)."""
        return (
            list(self.feats),
            self.reference_points,
            self.lidar2img,
            float(self.image_size[0]),
            float(self.image_size[1]),
            list(self.pc_range) if self.pc_range is not None else None,
            self.weights,
            float(self.eps),
        )

    def replace(self, **changes) -> Problem:
        return dataclasses.replace(self, **changes)

    def to(self, dtype: torch.dtype) -> Problem:
        return self.replace(
            feats=[f.to(dtype) for f in self.feats],
            reference_points=self.reference_points.to(dtype),
            lidar2img=self.lidar2img.to(dtype),
            weights=None if self.weights is None else self.weights.to(dtype),
        )

    def tensors(self) -> list[torch.Tensor]:
        """The differentiable inputs: feats..., reference_points, lidar2img[, weights]."""
        out = [*self.feats, self.reference_points, self.lidar2img]
        if self.weights is not None:
            out.append(self.weights)
        return out

    def with_tensors(self, tensors: Sequence[torch.Tensor]) -> Problem:
        L = len(self.feats)
        tensors = list(tensors)
        return self.replace(
            feats=tensors[:L],
            reference_points=tensors[L],
            lidar2img=tensors[L + 1],
            weights=tensors[L + 2] if self.weights is not None else None,
        )

    def leaves(self) -> Problem:
        """A copy whose tensors are fresh leaves requiring grad (values and strides kept)."""
        return self.with_tensors([t.detach().clone().requires_grad_(True) for t in self.tensors()])


# ---------------------------------------------------------------------------------------------------------
# The nuScenes rig
# ---------------------------------------------------------------------------------------------------------
def load_rig_json() -> dict:
    return json.loads(RIG_JSON.read_text(encoding="utf-8"))


def quat_wxyz_to_matrix(q: Sequence[float]) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose(entry: dict) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = quat_wxyz_to_matrix(entry["rotation"])
    m[:3, 3] = entry["translation"]
    return m


def pad_to(size: int, divisor: int = 32) -> int:
    return -(-size // divisor) * divisor


def fpn_shapes(padded_hw: tuple[int, int], strides: Sequence[int] = FPN_STRIDES) -> list[tuple[int, int]]:
    """Feature-map sizes of an FPN over the padded image (stride-2 convs round up)."""
    return [(-(-padded_hw[0] // s), -(-padded_hw[1] // s)) for s in strides]


@dataclass(frozen=True)
class Rig:
    lidar2img: np.ndarray  # (N, 4, 4) float64
    image_hw: tuple[int, int]  # resized image
    padded_hw: tuple[int, int]  # what the feature maps cover (the op's image_size)


def nuscenes_rig(scale: float = 1.0) -> Rig:
    """The 6-camera n015 rig for the image resized by ``scale`` (1.0: 900x1600, padded to 928x1600)."""
    rig = load_rig_json()
    sensors = rig["sensors"]
    h, w = round(FULL_HW[0] * scale), round(FULL_HW[1] * scale)
    lidar2ego = pose(sensors["LIDAR_TOP"])
    mats = []
    for name in CAM_ORDER:
        cam2lidar = np.linalg.inv(lidar2ego) @ pose(sensors[name])
        k4 = np.eye(4)
        k4[:3, :3] = np.asarray(sensors[name]["camera_intrinsic"], dtype=np.float64)
        k4[0] *= w / FULL_HW[1]
        k4[1] *= h / FULL_HW[0]
        k4[2, 2], k4[3, 3] = 1.0, 1.0
        mats.append(k4 @ np.linalg.inv(cam2lidar))
    return Rig(np.stack(mats), (h, w), (pad_to(h), pad_to(w)))


def random_rig(gen: np.random.Generator, n_cams: int, image_hw: tuple[int, int]) -> np.ndarray:
    """(N, 4, 4) lidar2img of cameras at random yaw/pitch/roll/position with random pinhole intrinsics."""
    h, w = image_hw
    mats = []
    for _ in range(n_cams):
        yaw = gen.uniform(-math.pi, math.pi)
        pitch = gen.uniform(-0.3, 0.3)
        roll = gen.uniform(-0.1, 0.1)
        fwd = np.array([math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch), math.sin(pitch)])
        up = np.array([0.0, 0.0, 1.0])
        right = np.cross(fwd, up)
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        c, s = math.cos(roll), math.sin(roll)
        right, down = c * right + s * down, -s * right + c * down
        cam2lidar = np.eye(4)
        cam2lidar[:3, 0], cam2lidar[:3, 1], cam2lidar[:3, 2] = right, down, fwd
        cam2lidar[:3, 3] = gen.uniform(-1.5, 1.5, 3)
        f = gen.uniform(0.4, 1.2) * w
        k4 = np.eye(4)
        k4[0, 0] = f * gen.uniform(0.95, 1.05)
        k4[1, 1] = f * gen.uniform(0.95, 1.05)
        k4[0, 1] = gen.uniform(-0.01, 0.01) * f  # skew
        k4[0, 2] = w / 2 + gen.uniform(-0.1, 0.1) * w
        k4[1, 2] = h / 2 + gen.uniform(-0.1, 0.1) * h
        mats.append(k4 @ np.linalg.inv(cam2lidar))
    return np.stack(mats)


# ---------------------------------------------------------------------------------------------------------
# Generic builders
# ---------------------------------------------------------------------------------------------------------
def make_feats(
    gen: torch.Generator, B: int, N: int, C: int, shapes: Sequence[tuple[int, int]], dtype: torch.dtype
) -> list[torch.Tensor]:
    return [torch.randn(B, N, C, h, w, generator=gen, dtype=torch.float64).to(dtype) for h, w in shapes]


def make_weights(
    gen: torch.Generator, B: int, Q: int, N: int, P: int, L: int, G: int | None, dtype: torch.dtype
) -> torch.Tensor:
    shape = (B, Q, N, P, L) if G is None else (B, Q, N, P, L, G)
    return torch.rand(*shape, generator=gen, dtype=torch.float64).to(dtype)


def metric_points(gen: torch.Generator, B: int, Q: int, P: int | None, pc_range=PC_RANGE) -> torch.Tensor:
    """Uniform points in the box, float64 (B, Q, 3) when P is None else (B, Q, P, 3)."""
    shape = (B, Q, 3) if P is None else (B, Q, P, 3)
    u = torch.rand(*shape, generator=gen, dtype=torch.float64)
    lo = torch.tensor(pc_range[:3], dtype=torch.float64)
    hi = torch.tensor(pc_range[3:], dtype=torch.float64)
    return u * (hi - lo) + lo


def place_in_view(
    gen: torch.Generator,
    points: torch.Tensor,
    mats: torch.Tensor,
    image_size: Sequence[float],
    fraction: float,
) -> torch.Tensor:
    """Replace a random ``fraction`` of the float64 points by unprojections of random pixels of random cameras."""
    B = points.shape[0]
    flat = points.reshape(B, -1, 3).clone()
    K = flat.shape[1]
    N = mats.shape[1]
    h, w = float(image_size[0]), float(image_size[1])
    for b in range(B):
        chosen = torch.rand(K, generator=gen, dtype=torch.float64) < fraction
        cams = torch.randint(0, N, (K,), generator=gen)
        u = (0.02 + 0.96 * torch.rand(K, generator=gen, dtype=torch.float64)) * w
        v = (0.02 + 0.96 * torch.rand(K, generator=gen, dtype=torch.float64)) * h
        d = 1 + 39 * torch.rand(K, generator=gen, dtype=torch.float64)
        hom = torch.stack([u * d, v * d, d, torch.ones_like(d)], -1)  # (K, 4)
        inv = torch.linalg.inv(mats[b].double())  # (N, 4, 4)
        world = torch.einsum("kij,kj->ki", inv[cams], hom)
        world = world[:, :3] / world[:, 3:]
        flat[b] = torch.where(chosen[:, None], world, flat[b])
    return flat.reshape(points.shape)


def normalise(points: torch.Tensor, pc_range=PC_RANGE) -> torch.Tensor:
    lo = points.new_tensor(pc_range[:3])
    hi = points.new_tensor(pc_range[3:])
    return (points - lo) / (hi - lo)


def build_problem(
    lidar2img: np.ndarray | torch.Tensor,
    image_size: tuple[int, int],
    shapes: Sequence[tuple[int, int]],
    *,
    B: int = 1,
    Q: int = 16,
    P: int | None = None,
    C: int = 8,
    weights: str = "none",  # "none" | "5d" | "6d"
    G: int = 2,
    normalised: bool = False,
    dtype: torch.dtype = torch.float64,
    seed: int = 0,
    pc_range: Sequence[float] = PC_RANGE,
    visible: float = 0.0,
) -> Problem:
    """Random feats/points/weights for the given cameras (shared by every batch element).

    Points are uniform in ``pc_range``; a fraction ``visible`` of them is instead put in front of a random
    camera at a random pixel (depth 1-40 m), so that small problems still have many valid samples.
    """
    gen = torch.Generator().manual_seed(seed)
    mats = torch.as_tensor(np.asarray(lidar2img), dtype=torch.float64)
    N = mats.shape[0]
    mats = mats.expand(B, N, 4, 4).clone()
    P_eff = 1 if P is None else P
    feats = make_feats(gen, B, N, C, shapes, dtype)
    points = metric_points(gen, B, Q, P, pc_range)
    if visible > 0:
        points = place_in_view(gen, points, mats, image_size, visible)
    pr = None
    if normalised:
        points = normalise(points, pc_range)
        pr = tuple(float(v) for v in pc_range)
    w = None
    if weights != "none":
        w = make_weights(gen, B, Q, N, P_eff, len(shapes), G if weights == "6d" else None, dtype)
    return Problem(
        feats=feats,
        reference_points=points.to(dtype),
        lidar2img=mats.to(dtype),
        image_size=(float(image_size[0]), float(image_size[1])),
        pc_range=pr,
        weights=w,
    )


def rig_problem(scale: float = 0.25, levels: int = 4, **kw) -> Problem:
    """The nuScenes rig at ``scale`` with its FPN pyramid (4 levels at strides 8/16/32/64)."""
    rig = nuscenes_rig(scale)
    shapes = fpn_shapes(rig.padded_hw)[:levels]
    return build_problem(rig.lidar2img, rig.padded_hw, shapes, **kw)


def random_rig_problem(
    seed: int = 0,
    n_cams: int = 4,
    image_hw: tuple[int, int] = (96, 160),
    shapes: Sequence[tuple[int, int]] = ((12, 20), (6, 10), (3, 5)),
    **kw,
) -> Problem:
    gen = np.random.default_rng(seed + 1000)
    mats = random_rig(gen, n_cams, image_hw)
    return build_problem(mats, image_hw, shapes, seed=seed, pc_range=(-20, -20, -3, 20, 20, 3), **kw)


# ---------------------------------------------------------------------------------------------------------
# Layouts (all differentiable, so gradients can be taken with respect to contiguous leaves)
# ---------------------------------------------------------------------------------------------------------
def channels_last(t: torch.Tensor) -> torch.Tensor:
    """Same values, C has stride 1 (memory order B, N, H, W, C)."""
    return t.permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3)


def transposed(t: torch.Tensor) -> torch.Tensor:
    """Same values, dense but with H and W swapped in memory (W not innermost)."""
    return t.transpose(3, 4).contiguous().transpose(3, 4)


def sliced(t: torch.Tensor) -> torch.Tensor:
    """Same values in a non-dense view: every other channel and column of a NaN-filled buffer, rows offset."""
    B, N, C, H, W = t.shape
    big = torch.full((B, N, 2 * C, H + 1, 2 * W), float("nan"), dtype=t.dtype)
    big[:, :, ::2, 1:, ::2] = t
    return big[:, :, ::2, 1:, ::2]


def sliced_channels_last(t: torch.Tensor) -> torch.Tensor:
    """Same values, C stride 1 but not dense (NaN padding after every pixel's C-vector)."""
    B, N, C, H, W = t.shape
    big = torch.full((B, N, H, W, C + 3), float("nan"), dtype=t.dtype)
    big[..., :C] = t.permute(0, 1, 3, 4, 2)
    return big[..., :C].permute(0, 1, 4, 2, 3)


LAYOUTS = {
    "nchw": lambda t: t.contiguous(),
    "channels_last": channels_last,
    "transposed": transposed,
    "sliced": sliced,
    "sliced_channels_last": sliced_channels_last,
}
ALL_LAYOUTS = (*LAYOUTS, "mixed")


def relayout_feats(feats: Sequence[torch.Tensor], layout: str) -> list[torch.Tensor]:
    """``layout`` applied to every level; "mixed" alternates channels-last and NCHW levels."""
    if layout == "mixed":
        return [channels_last(f) if i % 2 == 0 else f.contiguous() for i, f in enumerate(feats)]
    return [LAYOUTS[layout](f) for f in feats]


def relayout(problem: Problem, layout: str) -> Problem:
    return problem.replace(feats=relayout_feats(problem.feats, layout))


# ---------------------------------------------------------------------------------------------------------
# Geometry helpers (float64, independent of the op): projections, tap positions, safe gradcheck points
# ---------------------------------------------------------------------------------------------------------
def project_numpy(problem: Problem) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(gx, gy, depth) of every (b, q, n, p) as float64 arrays (B, Q, N, P)."""
    pts = problem.reference_points.detach().double()
    if pts.dim() == 3:
        pts = pts.unsqueeze(2)
    if problem.pc_range is not None:
        lo = pts.new_tensor(problem.pc_range[:3])
        hi = pts.new_tensor(problem.pc_range[3:])
        pts = pts * (hi - lo) + lo
    m = problem.lidar2img.detach().double()
    homog = torch.cat([pts, torch.ones_like(pts[..., :1])], -1)  # (B, Q, P, 4)
    h = torch.einsum("bnij,bqpj->bqnpi", m[:, :, :3, :], homog)
    depth = h[..., 2]
    with np.errstate(all="ignore"):
        gx = (h[..., 0] / depth / problem.image_size[1] - 0.5) * 2
        gy = (h[..., 1] / depth / problem.image_size[0] - 0.5) * 2
    return gx.numpy(), gy.numpy(), depth.numpy()


def touched_pixels(problem: Problem) -> list[torch.Tensor]:
    """Per level, a bool (B, N, H, W) map of the pixels some valid projection's bilinear taps read."""
    gx, gy, depth = project_numpy(problem)
    with np.errstate(invalid="ignore"):
        valid = (
            np.isfinite(gx) & np.isfinite(gy) & (depth > problem.eps) & (np.abs(gx) < 1) & (np.abs(gy) < 1)
        )
    b, _, n, _ = np.nonzero(valid)
    out = []
    for f in problem.feats:
        B, N, _, H, W = f.shape
        used = np.zeros((B, N, H, W), dtype=bool)
        x0 = np.floor(((gx[valid] + 1) * W - 1) / 2).astype(np.int64)
        y0 = np.floor(((gy[valid] + 1) * H - 1) / 2).astype(np.int64)
        for dy in (0, 1):
            for dx in (0, 1):
                x, y = x0 + dx, y0 + dy
                inside = (x >= 0) & (x < W) & (y >= 0) & (y < H)
                used[b[inside], n[inside], y[inside], x[inside]] = True
        out.append(torch.from_numpy(used))
    return out


def tap_margin(problem: Problem) -> float:
    """Smallest distance (in level pixels) of a valid projection to a tap boundary or the image border.

    Finite differences are only meaningful where the sampled function is smooth: away from integer source
    indices (where the bilinear taps switch) and from gx, gy = +-1 (where the mask switches).
    """
    gx, gy, depth = project_numpy(problem)
    valid = np.isfinite(gx) & np.isfinite(gy) & (depth > problem.eps) & (np.abs(gx) < 1) & (np.abs(gy) < 1)
    if not valid.any():
        return math.inf
    margin = math.inf
    for f in problem.feats:
        H, W = f.shape[3], f.shape[4]
        ix = ((gx[valid] + 1) * W - 1) / 2
        iy = ((gy[valid] + 1) * H - 1) / 2
        for i, size in ((ix, W), (iy, H)):
            margin = min(margin, float(np.min(np.abs(i - np.round(i)))))  # tap switch at integer i
            margin = min(margin, float(np.min(i + 0.5)), float(np.min(size - 0.5 - i)))  # g = -1, +1
    return margin


def gradcheck_problem(
    builder, *, min_margin: float = 2e-3, min_valid: int = 3, tries: int = 200, **kw
) -> Problem:
    """The first seed's problem whose valid projections all keep ``min_margin`` px from tap boundaries."""
    for seed in range(tries):
        problem = builder(seed=seed, **kw)
        gx, gy, depth = project_numpy(problem)
        valid = (depth > problem.eps) & (np.abs(gx) < 1) & (np.abs(gy) < 1)
        if valid.sum() >= min_valid and tap_margin(problem) >= min_margin:
            return problem
    raise RuntimeError("no gradcheck-safe problem found")


def numpy_sampling(problem: Problem) -> tuple[np.ndarray, np.ndarray]:
    """An independent scalar oracle (plain Python/numpy float64 loops, no grid_sample): out (B, Q, C), mask.

    Spells out the contract: h = M[:3] @ (x, y, z, 1), valid = finite & h_z > eps & |g| < 1, source index
    i = ((g + 1) size - 1) / 2, bilinear taps with zeros outside, masked average over L * #valid or weights.
    """
    pts = problem.reference_points.detach().double().numpy()
    if pts.ndim == 3:
        pts = pts[:, :, None]
    if problem.pc_range is not None:
        lo, hi = np.array(problem.pc_range[:3]), np.array(problem.pc_range[3:])
        pts = pts * (hi - lo) + lo
    mats = problem.lidar2img.detach().double().numpy()
    feats = [f.detach().double().numpy() for f in problem.feats]
    w = None if problem.weights is None else problem.weights.detach().double().numpy()
    if w is not None and w.ndim == 5:
        w = w[..., None]
    B, Q, P, _ = pts.shape
    N, C, L = feats[0].shape[1], feats[0].shape[2], len(feats)
    H_img, W_img = problem.image_size
    out = np.zeros((B, Q, C))
    mask = np.zeros((B, Q, N, P), dtype=bool)
    for b in range(B):
        for q in range(Q):
            total, count = np.zeros(C), 0
            for n in range(N):
                m = mats[b, n]
                for p in range(P):
                    x, y, z = (float(v) for v in pts[b, q, p])
                    with np.errstate(all="ignore"):
                        h = [m[r, 0] * x + m[r, 1] * y + m[r, 2] * z + m[r, 3] for r in range(3)]
                        ok = bool(
                            np.isfinite(m[:3]).all() and np.isfinite([x, y, z]).all() and np.isfinite(h).all()
                        )
                        ok = ok and h[2] > problem.eps
                        if ok:
                            gx = (h[0] / h[2] / W_img - 0.5) * 2
                            gy = (h[1] / h[2] / H_img - 0.5) * 2
                            ok = -1 < gx < 1 and -1 < gy < 1
                    mask[b, q, n, p] = ok
                    if not ok:
                        continue
                    count += 1
                    for level, f in enumerate(feats):
                        Hl, Wl = f.shape[3], f.shape[4]
                        ix, iy = ((gx + 1) * Wl - 1) / 2, ((gy + 1) * Hl - 1) / 2
                        x0, y0 = math.floor(ix), math.floor(iy)
                        sample = np.zeros(C)
                        for yy, xx, wt in (
                            (y0, x0, (x0 + 1 - ix) * (y0 + 1 - iy)),
                            (y0, x0 + 1, (ix - x0) * (y0 + 1 - iy)),
                            (y0 + 1, x0, (x0 + 1 - ix) * (iy - y0)),
                            (y0 + 1, x0 + 1, (ix - x0) * (iy - y0)),
                        ):
                            if 0 <= xx < Wl and 0 <= yy < Hl:
                                sample += wt * f[b, n, :, yy, xx]
                        if w is None:
                            total += sample
                        else:
                            G = w.shape[-1]
                            total += sample * np.repeat(w[b, q, n, p, level], C // G)
            out[b, q] = total / max(1, L * count) if w is None else total
    return out, mask


# ---------------------------------------------------------------------------------------------------------
# Hand-made border cases with exactly representable projections
# ---------------------------------------------------------------------------------------------------------
BORDER_IMAGE_HW = (4, 8)
BORDER_EPS = 0.25
_T = 2.0**-10  # a small offset, exact in float32

# (x, y, z, expected valid) through camera 0 (identity: u = x / z, v = y / z) on an 8x4 (W x H) image.
BORDER_POINTS: list[tuple[tuple[float, float, float], bool, str]] = [
    ((4.0, 2.0, 1.0), True, "centre"),
    ((0.0, 2.0, 1.0), False, "gx == -1"),
    ((8.0, 2.0, 1.0), False, "gx == +1"),
    ((4.0, 0.0, 1.0), False, "gy == -1"),
    ((4.0, 4.0, 1.0), False, "gy == +1"),
    ((0.0, 0.0, 1.0), False, "corner"),
    ((_T, 2.0, 1.0), True, "just inside left"),
    ((8.0 - _T, 2.0, 1.0), True, "just inside right"),
    ((4.0, _T, 1.0), True, "just inside top"),
    ((4.0, 4.0 - _T, 1.0), True, "just inside bottom"),
    ((_T, _T, 1.0), True, "just inside corner"),
    ((8.0 - _T, 4.0 - _T, 1.0), True, "just inside far corner"),
    ((-_T, 2.0, 1.0), False, "just outside left"),
    ((8.0 + _T, 2.0, 1.0), False, "just outside right"),
    ((4.0, -_T, 1.0), False, "just outside top"),
    ((4.0, 4.0 + _T, 1.0), False, "just outside bottom"),
    ((20.0, 2.0, 1.0), False, "far outside"),
    ((4.0, 2.0, -1.0), False, "behind"),
    ((-4.0, -2.0, -1.0), False, "behind, would project to the centre"),
    ((0.0, 0.0, 0.0), False, "depth 0"),
    ((1.0, 0.5, BORDER_EPS), False, "depth == eps"),
    ((2.0, 1.0, 2 * BORDER_EPS), True, "depth == 2 eps"),
    ((1.0 + _T, 0.5 + _T, BORDER_EPS + _T), True, "depth just above eps"),
    ((2.5, 1.5, 1.0), True, "on a tap boundary of level 0 (ix = 2, iy = 1)"),
    ((6.0, 3.0, 1.0), True, "quarter point"),
]


def border_problem(dtype: torch.dtype, *, weights: str = "none", C: int = 4, seed: int = 0) -> Problem:
    """Two cameras with integer matrices: camera 0 identity, camera 1 u = (2x + 1) / z, v = (2y - 1) / z."""
    gen = torch.Generator().manual_seed(seed)
    cam0 = torch.eye(4, dtype=torch.float64)
    cam1 = torch.tensor([[2.0, 0, 0, 1], [0, 2, 0, -1], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=torch.float64)
    mats = torch.stack([cam0, cam1])[None]
    points = torch.tensor([p for p, _, _ in BORDER_POINTS], dtype=torch.float64)[None]
    Q = points.shape[1]
    shapes = [(4, 8), (2, 4), (1, 1), (3, 5)]
    feats = make_feats(gen, 1, 2, C, shapes, dtype)
    w = None
    if weights != "none":
        w = make_weights(gen, 1, Q, 2, 1, len(shapes), 2 if weights == "6d" else None, dtype)
    return Problem(
        feats=feats,
        reference_points=points.to(dtype),
        lidar2img=mats.to(dtype),
        image_size=(float(BORDER_IMAGE_HW[0]), float(BORDER_IMAGE_HW[1])),
        weights=w,
        eps=BORDER_EPS,
    )
