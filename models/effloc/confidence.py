"""How far a regressed pose can be trusted: the scene index and the confidence score.

An absolute pose regressor behaves like image retrieval (Sattler et al., CVPR 2019),
so its own image descriptor and the training frames' poses check the pose it
regresses. The export stores, for every training frame, the network's descriptor
(the pooled backbone feature, L2-normalised, quantised to int8), the frame's pose
and its name: the scene index. For a query, with its descriptor and regressed pose:

  similarity   cosine of the query's descriptor with its nearest training frame's
  agreement    median distance (m) and angle (deg) from the regressed pose to the
               poses of the K = 5 most similar training frames
  in_scene     similarity >= the threshold that keeps 95 % of the calibration frames
  expected_error  exp(a0 + a1 ln(agreement + floor) + a2 similarity), fitted by least
               squares on held-out calibration frames with ground truth (position and
               rotation apart): the error such a frame typically has (rotation at
               most 180 deg)
  score        gate(similarity) / (1 + sqrt(expected_m / typical_m * expected_deg /
               typical_deg)): the gate, a logistic step at the threshold, is ~1 inside
               the scene and ~0 outside; the second factor is 1/2 for a frame whose
               expected error is the calibration frames' median, -> 1 when far smaller,
               -> 0 when far larger.

The service computes exactly this in Rust (crates/effloc-confidence/src/index.rs) with the same
integer arithmetic: both quantise the query to int8 with one scale (max |x| / 127,
rounded half to even), take exact integer dot products and divide by the codes'
exact norms, so both rank the same neighbours.
"""

from __future__ import annotations

import base64
import json
from dataclasses import asdict, dataclass

import numpy as np

INDEX_FORMAT = "1"
K = 5
# Floors inside the logarithms: agreement of 0 (a frame on a training frame) must not
# send the expected error to zero.
AGREEMENT_FLOOR_M = 0.05
AGREEMENT_FLOOR_DEG = 1.0
ERROR_FLOOR = 1e-3
# The calibration frames an in_scene threshold keeps.
KEEP_IN_SCENE = 0.95
# The gate rises from 0.5 at the threshold to 1/(1+e^-4) = 0.98 at the calibration
# frames' median similarity.
GATE_STEPS = 4.0

KEY_HEADER = "effloc.index"
KEY_DESCRIPTORS = "effloc.index.descriptors"
KEY_POSES = "effloc.index.poses"
KEY_NAMES = "effloc.index.names"
INDEX_KEYS = (KEY_HEADER, KEY_DESCRIPTORS, KEY_POSES, KEY_NAMES)


def quantize(vectors: np.ndarray) -> np.ndarray:
    """Rows -> int8 codes with one scale per row (max |x| / 127, half to even). The
    codes' direction is the row's: cosines need no scale, only the codes' norms."""
    v = np.asarray(vectors, np.float32)
    peak = np.abs(v).max(axis=1, keepdims=True)
    scale = np.where(peak > 0, peak / np.float32(127.0), np.float32(1.0)).astype(np.float32)
    return np.clip(np.rint(v / scale), -127, 127).astype(np.int8)


def code_norms(codes: np.ndarray) -> np.ndarray:
    """Exact Euclidean norms of int8 code rows (integer sum of squares, then sqrt)."""
    c = codes.astype(np.int64)
    return np.sqrt((c * c).sum(axis=1).astype(np.float64))


@dataclass
class Calibration:
    """What the score needs beyond the index, fitted on held-out frames."""

    threshold: float  # in_scene: similarity >= threshold
    median_similarity: float
    position_coef: list[float]  # ln err_m ~ c0 + c1 ln(agreement_m + floor) + c2 similarity
    rotation_coef: list[float]
    typical_error_m: float  # calibration frames' median errors
    typical_error_deg: float
    frames: int
    source: str  # which frames: e.g. "val split (seq-07), 100 frames"


@dataclass
class SceneIndex:
    """The training frames as the confidence sees them."""

    codes: np.ndarray  # int8 [N, D]
    positions: np.ndarray  # float32 [N, 3], metres
    quaternions: np.ndarray  # float32 [N, 4], w first
    names: list[str]
    descriptor: str = "network descriptor"
    calibration: Calibration | None = None

    def __post_init__(self):
        self.norms = code_norms(self.codes)

    @classmethod
    def build(cls, descriptors: np.ndarray, positions: np.ndarray, quaternions: np.ndarray, names: list[str],
              descriptor: str = "network descriptor") -> "SceneIndex":
        return cls(quantize(descriptors), np.asarray(positions, np.float32), np.asarray(quaternions, np.float32),
                   list(names), descriptor)

    def __len__(self) -> int:
        return len(self.names)

    @property
    def dim(self) -> int:
        return int(self.codes.shape[1])

    def similarities(self, descriptors: np.ndarray) -> np.ndarray:
        """Cosine [Q, N] of queries (raw descriptors, any scale) with every training frame."""
        q = quantize(descriptors).astype(np.int64)
        dots = q @ self.codes.astype(np.int64).T  # exact integers
        denominator = code_norms(q.astype(np.int8))[:, None] * self.norms[None, :]
        # Clipped: a frame identical to a training frame may round to 1 + 1 ulp.
        return np.clip(dots / np.where(denominator > 0, denominator, 1.0), -1.0, 1.0)

    def nearest(self, descriptors: np.ndarray, k: int = K) -> tuple[np.ndarray, np.ndarray]:
        """(indices [Q, k], similarities [Q, k]) of the k most similar training frames,
        most similar first; ties go to the lower index (as in the service)."""
        sim = self.similarities(descriptors)
        k = min(k, sim.shape[1])
        # A stable sort on -sim keeps equal similarities in index order.
        order = np.argsort(-sim, axis=1, kind="stable")[:, :k]
        return order, np.take_along_axis(sim, order, axis=1)

    # --- inside the ONNX file ----------------------------------------------------
    def to_metadata(self) -> dict[str, str]:
        if self.calibration is None:
            raise ValueError("calibrate the index before writing it")
        header = {"format": INDEX_FORMAT, "frames": len(self), "dim": self.dim, "k": K,
                  "descriptor": self.descriptor, "descriptor_output": "descriptor", "dtype": "int8",
                  "agreement_floor_m": AGREEMENT_FLOOR_M, "agreement_floor_deg": AGREEMENT_FLOOR_DEG,
                  "gate_steps": GATE_STEPS, "calibration": asdict(self.calibration)}
        poses = np.concatenate([self.positions, self.quaternions], axis=1).astype("<f4")
        return {KEY_HEADER: json.dumps(header),
                KEY_DESCRIPTORS: base64.b64encode(self.codes.astype(np.int8).tobytes()).decode(),
                KEY_POSES: base64.b64encode(poses.tobytes()).decode(),
                KEY_NAMES: "\n".join(self.names)}

    @classmethod
    def from_metadata(cls, meta: dict[str, str]) -> "SceneIndex | None":
        if KEY_HEADER not in meta:
            return None
        header = json.loads(meta[KEY_HEADER])
        n, d = int(header["frames"]), int(header["dim"])
        codes = np.frombuffer(base64.b64decode(meta[KEY_DESCRIPTORS]), np.int8).reshape(n, d)
        poses = np.frombuffer(base64.b64decode(meta[KEY_POSES]), "<f4").reshape(n, 7)
        names = meta[KEY_NAMES].split("\n") if n else []
        index = cls(codes.copy(), poses[:, :3].copy(), poses[:, 3:].copy(), names, header["descriptor"])
        index.calibration = Calibration(**header["calibration"])
        return index


def angles_deg(q: np.ndarray, others: np.ndarray) -> np.ndarray:
    """2 acos |<q, o>| in degrees, q [..., 4] against others [..., 4] (normalised here)."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    o = others / np.linalg.norm(others, axis=-1, keepdims=True)
    d = np.clip(np.abs((q * o).sum(axis=-1)), 0.0, 1.0)
    return np.degrees(2.0 * np.arccos(d))


@dataclass
class Evidence:
    """What the index says about each of Q frames."""

    neighbours: np.ndarray  # [Q, k] training-frame indices, most similar first
    similarity: np.ndarray  # [Q] to the nearest
    agreement_m: np.ndarray  # [Q]
    agreement_deg: np.ndarray  # [Q]


def gather(index: SceneIndex, descriptors: np.ndarray, positions: np.ndarray, quaternions: np.ndarray,
           k: int = K) -> Evidence:
    neighbours, sims = index.nearest(descriptors, k)
    p = np.asarray(positions, np.float64)[:, None, :]
    q = np.asarray(quaternions, np.float64)[:, None, :]
    dist = np.linalg.norm(p - index.positions[neighbours].astype(np.float64), axis=2)
    angle = angles_deg(np.broadcast_to(q, (len(neighbours), neighbours.shape[1], 4)),
                       index.quaternions[neighbours].astype(np.float64))
    return Evidence(neighbours, sims[:, 0], np.median(dist, axis=1), np.median(angle, axis=1))


def _design(agreement: np.ndarray, floor: float, similarity: np.ndarray) -> np.ndarray:
    return np.stack([np.ones_like(similarity), np.log(agreement + floor), similarity], axis=1)


def calibrate(evidence: Evidence, err_m: np.ndarray, err_deg: np.ndarray, source: str) -> Calibration:
    """Fit the threshold and the expected-error models on held-out frames with truth."""
    if len(err_m) < 8:
        raise ValueError(f"calibration needs at least 8 held-out frames with ground truth, got {len(err_m)}")
    sim = evidence.similarity
    threshold = float(np.quantile(sim, 1.0 - KEEP_IN_SCENE))
    fit = lambda x, e: np.linalg.lstsq(x, np.log(e + ERROR_FLOOR), rcond=None)[0]  # noqa: E731
    position = fit(_design(evidence.agreement_m, AGREEMENT_FLOOR_M, sim), err_m)
    rotation = fit(_design(evidence.agreement_deg, AGREEMENT_FLOOR_DEG, sim), err_deg)
    return Calibration(threshold=threshold, median_similarity=float(np.median(sim)),
                       position_coef=[float(c) for c in position], rotation_coef=[float(c) for c in rotation],
                       typical_error_m=float(np.median(err_m)), typical_error_deg=float(np.median(err_deg)),
                       frames=int(len(err_m)), source=source)


@dataclass
class Confidences:
    """Per frame: what the service answers in `confidence`."""

    score: np.ndarray
    in_scene: np.ndarray
    expected_m: np.ndarray
    expected_deg: np.ndarray
    evidence: Evidence


def assess(index: SceneIndex, descriptors: np.ndarray, positions: np.ndarray,
           quaternions: np.ndarray) -> Confidences:
    c = index.calibration
    ev = gather(index, descriptors, positions, quaternions)
    expected_m = np.exp(_design(ev.agreement_m, AGREEMENT_FLOOR_M, ev.similarity) @ np.array(c.position_coef))
    # No rotation is more than 180 degrees off.
    expected_deg = np.minimum(np.exp(_design(ev.agreement_deg, AGREEMENT_FLOOR_DEG, ev.similarity)
                                     @ np.array(c.rotation_coef)), 180.0)
    width = max((c.median_similarity - c.threshold) / GATE_STEPS, 1e-3)
    gate = 1.0 / (1.0 + np.exp(-(ev.similarity - c.threshold) / width))
    relative = np.sqrt(expected_m / c.typical_error_m * expected_deg / c.typical_error_deg)
    score = gate / (1.0 + relative)
    return Confidences(score, ev.similarity >= c.threshold, expected_m, expected_deg, ev)


# --- how well a score ranks ----------------------------------------------------------

def auroc(positive: np.ndarray, negative: np.ndarray) -> float:
    """P(score of a positive > score of a negative), ties counting half (Mann-Whitney)."""
    pos, neg = np.asarray(positive, np.float64), np.asarray(negative, np.float64)
    if not len(pos) or not len(neg):
        return float("nan")
    greater = (pos[:, None] > neg[None, :]).sum()
    ties = (pos[:, None] == neg[None, :]).sum()
    return float((greater + 0.5 * ties) / (len(pos) * len(neg)))


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rank correlation (average ranks for ties)."""
    def ranks(x):
        x = np.asarray(x, np.float64)
        order = np.argsort(x, kind="stable")
        r = np.empty(len(x))
        r[order] = np.arange(len(x))
        for value in np.unique(x):  # average ranks of ties
            tied = x == value
            r[tied] = r[tied].mean()
        return r

    ra, rb = ranks(a), ranks(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    denominator = np.sqrt((ra * ra).sum() * (rb * rb).sum())
    return float((ra * rb).sum() / denominator) if denominator > 0 else float("nan")


def sparsification(errors: np.ndarray, score: np.ndarray, fractions: np.ndarray, statistic=np.median) -> dict:
    """The statistic of the errors of the most confident fraction x of frames, for each
    x, by score and by the oracle ordering (the truly best first)."""
    errors = np.asarray(errors, np.float64)
    by_score = np.argsort(-np.asarray(score), kind="stable")
    by_truth = np.argsort(errors, kind="stable")
    kept = [max(1, int(round(f * len(errors)))) for f in fractions]
    return {"fractions": [float(f) for f in fractions],
            "score": [float(statistic(errors[by_score[:n]])) for n in kept],
            "oracle": [float(statistic(errors[by_truth[:n]])) for n in kept]}


def gap_closed(errors: np.ndarray, score: np.ndarray, fraction: float = 0.5, q: float = 90.0) -> float:
    """How far keeping the most confident `fraction` moves the q-th percentile error from
    keeping all frames towards the oracle's best `fraction`: 1 = as good as the oracle."""
    errors = np.asarray(errors, np.float64)
    n = max(1, int(round(fraction * len(errors))))
    everything = np.percentile(errors, q)
    confident = np.percentile(errors[np.argsort(-np.asarray(score), kind="stable")[:n]], q)
    oracle = np.percentile(np.sort(errors)[:n], q)
    return float((everything - confident) / (everything - oracle)) if everything > oracle else float("nan")
