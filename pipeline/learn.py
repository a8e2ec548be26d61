"""Stage 4: learn the character's sensory-motor map by exploring its own arm (dsmc.md §4), cached on disk."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

import pipeline
from pipeline.canonical import write_bytes_atomic
from pipeline.config import LearnConfig
from pipeline.errors import ConfigError, InputError, SchemaError
from pipeline.grnn import GRNNRegressor, unit_rows
from pipeline.provenance import code_version
from pipeline.sim.body_schema import SENSE_WIDTH, sensed_rows
from pipeline.sim.character import Character
from pipeline.sim.dsmc import mirror_coordinates, mirror_direction
from pipeline.sim.kinematics import arm_sensors

MAP_SOURCES = ("learn.py", "grnn.py", "neighbours.py", "canonical", "sim", "characters")
"""The package files that shape a learned map (the learners, the map, its file format, the character and its
kinematics): their code version is part of the cache key, so a change to any of them relearns the map."""


QUALITY_PAIRS = 2000
"""Held-out (posture, direction) pairs of the map-quality measure (dsmc.md §3.7)."""
QUALITY_SEED = 20070
"""Seed of the held-out pairs: fixed, so maps of every seed, size and learner are judged on the same pairs."""
QUALITY_STEP = 1e-3
"""rad: the joint step along the map's answer whose hand motion the quality measure compares with the goal."""

Progress = Callable[[int, int], None]
"""``progress(stored, target)``: called after each chunk of candidates with the samples stored so far."""

# Candidates are drawn from the seeded generator in blocks of this many, whatever the chunking of the
# map queries, so that the n-th candidate is the same for every chunking (the map does not depend on it).
_GEN_BLOCK = 4096
# A hand displacement shorter than this (m) has no usable direction: the candidate is skipped.
_TINY = 1e-12
# Relative slack of the "a new sample may have entered this query's K nearest" test: erring towards
# "it may have" only costs a recomputation, never a different map.
_STALE_SLACK = 1e-9
CHUNK_MAX = 2048
"""Most candidates a chunk answers in one batched search (speed only: the map is the same for any chunking)."""
_ACCEPTANCE_BINS = 10
_ACCEPT_WINDOW = 1000  # active: candidates per acceptance check
_EPS_SENSORY_SHRINK = 0.85  # active: eps_sensory is multiplied by this when acceptance falls too low
_EPS_SENSORY_FLOOR_DEG = 2.0  # active: ...but never below this angle


# ---------------------------------------------------------------------------------------------
# Checks and small helpers
# ---------------------------------------------------------------------------------------------


def check_config(character: Character, cfg: LearnConfig) -> None:
    """Raise ConfigError (one line) where the learner's arm is not one of the character's (the ranges of
    ``cfg`` were checked when it was made)."""
    if cfg.side not in character.sides:
        raise ConfigError(
            "config", f"learn.side: {character.name} has no {cfg.side!r} arm; sides: {', '.join(character.sides)}"
        )


def _cos_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cosine of the angle between ``a`` and unit ``b`` ``(M, 3)``; -1 where ``a`` is shorter than _TINY."""
    na = np.sqrt(np.einsum("mi,mi->m", a, a))
    dots = np.einsum("mi,mi->m", a, b)
    return np.divide(dots, na, out=np.full(a.shape[0], -1.0), where=na > _TINY)


# ---------------------------------------------------------------------------------------------
# Exploration candidates (independent of the map: drawn and moved through FK in blocks)
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Block:
    """One block of exploration candidates, every array indexed by candidate.

    Attributes:
        y: ``(B, n)`` random postures, rad, uniform in the joint limits.
        s0: ``(B, 3)`` FK(y), world, m.
        X: ``(B, n + 3)`` map inputs [y, ds], ds = unit(FK(y + dy) - FK(y)) (``(0, 0, 1)`` where invalid).
        u: ``(B, n)`` map outputs unit(dy), dy the actual (limit-clipped) exploratory step, rad.
        g: ``(B,)`` gains |FK(y + dy) - FK(y)| / |dy|, m/rad.
        valid: ``(B,)`` bool: the step moved the hand (by more than _TINY) and was not clipped to nothing.
    """

    y: np.ndarray
    s0: np.ndarray
    X: np.ndarray
    u: np.ndarray
    g: np.ndarray
    valid: np.ndarray


def _draw_block(body: Character, cfg: LearnConfig, rng: np.random.Generator) -> _Block:
    arm = body.arm(cfg.side)
    lo, hi = arm.lower, arm.upper
    y = rng.uniform(lo, hi, (_GEN_BLOCK, arm.n))
    z = rng.standard_normal((_GEN_BLOCK, arm.n))
    if cfg.learner == "active":
        # dsmc.md §4.2: a step covariance shrinking near the limits makes the map's conditional mean
        # a weighted pseudo-inverse that keeps away from them (§3.7).
        z *= np.minimum(y - lo, hi - y) / (0.5 * (hi - lo)) + 0.05
    step = cfg.step_rad * unit_rows(z)
    # Clipped, not redrawn: near a limit the samples only hold inward motion of that joint (§4.1).
    dy = np.clip(y + step, lo, hi) - y
    s = body.fk_many(cfg.side, np.vstack([y, y + dy]))
    s0, ds = s[:_GEN_BLOCK], s[_GEN_BLOCK:] - s[:_GEN_BLOCK]
    n_ds = np.sqrt(np.einsum("mi,mi->m", ds, ds))
    n_dy = np.sqrt(np.einsum("mn,mn->m", dy, dy))
    valid = (n_ds > _TINY) & (n_dy > 0.0)
    unit_ds = np.where(valid[:, None], ds / np.where(valid, n_ds, 1.0)[:, None], np.array([0.0, 0.0, 1.0]))
    u = dy / np.where(n_dy > 0, n_dy, 1.0)[:, None]
    g = np.where(valid, n_ds / np.where(n_dy > 0, n_dy, 1.0), 0.0)
    X = np.ascontiguousarray(np.hstack([y, unit_ds]))
    return _Block(y, s0, X, u, g, valid)


# ---------------------------------------------------------------------------------------------
# The learners
# ---------------------------------------------------------------------------------------------


def learn_map(
    character: Character, cfg: LearnConfig, progress: Progress | None = None, *, chunk_max: int = CHUNK_MAX
) -> tuple[GRNNRegressor, dict[str, Any]]:
    """Learn the map f(q, ds) -> unit dq of one arm by exploring it kinematically (dsmc.md §4.1, §4.2 A).

    Each candidate is a random posture y (uniform in the joint limits), a small random joint step
    dy = step_rad * unit(z), z ~ N(0, I) (active: z_j scaled by h_j(y)), clipped at the
    limits, and the observed hand direction ds = unit(FK(y + dy) - FK(y)) from exact forward kinematics
    (no dynamics). The first K valid candidates are always stored; afterwards a candidate is stored when

    * naive: the map's answer misses the candidate's own step, |unit(f(y, ds)) - unit(dy)| > eps_i, with
      eps_i = max(eps_min, eps_start * (1 - i/p)^0.5) and i the samples stored so far;
    * active: the map's own step misses the hand direction: the angle between
      FK(clip(y + step_rad * unit(f(y, ds)))) - FK(y) and ds exceeds eps, which starts at
      eps_sensory_deg and shrinks by 0.85 (not below 2 deg) whenever fewer than min_acceptance of a
      window of 1000 candidates were stored, so that large maps stay affordable.

    A stored sample is input [y (rad), ds (unit)], output unit(dy) and gain |Δs|/|dy| (m/rad), and what
    the arm sensed at y (end point, hand frame, swivel: ``model.extra_["senses"]``, its body schema for the
    hand orientation and swivel tasks, pipeline/sim/body_schema.py).

    The result is exactly that of testing the candidates one by one against the map as it grows
    (``chunk_max=1``). For speed, a chunk of candidates is answered in one batched search with the map as it
    stood at the chunk start, the active probes go through one batched FK, and a candidate whose K-th
    neighbour radius a sample stored later in the chunk falls inside is answered again, alone (index
    search, and DART's ``fk`` for the probe, which agrees with ``fk_many`` to about 1e-16 m), before its
    test. Candidates are drawn in fixed blocks, so the map depends on the config and seed, never on
    ``chunk_max``. The character's own state is left untouched (a reset clone is explored).

    Args:
        character: the character; its ``cfg.side`` arm is explored.
        cfg: the learner settings.
        progress: optional ``progress(stored, target)`` callback.
        chunk_max: most candidates answered per batched search (speed only: the map is the same for any).

    Returns:
        ``(model, stats)``: the map (compacted), and a JSON-ready dict: ``learner``, ``side``, ``samples``
        (stored), ``samples_requested``, ``candidates``, ``invalid_candidates``, ``acceptance`` (stored /
        candidates), ``acceptance_trace`` (``[samples stored at the end of the bin, acceptance in the
        bin]`` for 10 bins of stored samples), ``recomputed`` (answers recomputed alone), ``seconds``,
        ``samples_per_s``, ``candidates_per_s``, ``bytes_per_sample``, ``quality`` (see
        :func:`map_quality`), ``quality_seconds``, ``stopped_early`` and ``warnings``.
    """
    check_config(character, cfg)
    body = character.clone()
    body.reset()  # explore from the neutral state, whatever the caller's character is doing
    arm = body.arm(cfg.side)
    p, K = cfg.samples, cfg.n_neighbors
    active = cfg.learner == "active"
    model = GRNNRegressor(
        n_neighbors=K, taper=cfg.taper, state_scale=cfg.state_scale, sensory_scale=cfg.sensory_scale, n_state=arm.n
    )
    rng = np.random.default_rng(cfg.seed)
    eps_deg = cfg.eps_sensory_deg
    cos_eps = math.cos(math.radians(eps_deg))
    win_candidates = win_stored = 0  # the active learner's acceptance window
    max_candidates = p * cfg.max_candidates_factor if active else None
    stored_at = np.empty(p, dtype=np.int64)  # candidates drawn when sample i was stored
    n = candidates = invalid = recomputed = 0
    scale: np.ndarray | None = None
    recent = 1.0  # running acceptance, for the chunk size
    warnings: list[str] = []
    block, pos = _draw_block(body, cfg, rng), 0
    t0 = time.perf_counter()
    while n < p:
        if max_candidates is not None and candidates >= max_candidates:
            warnings.append(
                f"stopped after {candidates} candidates (samples x learn.max_candidates_factor) with {n} of {p} "
                f"samples stored: acceptance too rare at eps = {eps_deg:.3g} deg (raise learn.min_acceptance)"
            )
            break
        if pos == _GEN_BLOCK:
            block, pos = _draw_block(body, cfg, rng), 0
        if n < K:
            m = K - n  # all of them are stored: no query yet
        else:
            # Each chunk costs a fixed overhead (a batched search, a batched FK: ~300 us); each answer a
            # stored sample invalidates costs one lone search (~100 us). About (recent * m / 2) * K / n of
            # a chunk's m answers go stale, so m ~ sqrt(6 n / (recent K)) balances the two.
            m = max(8, int(math.sqrt(6.0 * n / (max(recent, 0.01) * K))))
        m = min(m, chunk_max, _GEN_BLOCK - pos)
        if max_candidates is not None:
            m = min(m, max_candidates - candidates)
        sl = slice(pos, pos + m)
        X, u, g, valid = block.X[sl], block.u[sl], block.g[sl], block.valid[sl]
        batched = n >= K
        if batched:
            if scale is None:
                scale = np.asarray(model.scale_)
            Z = X * scale  # what the index stores for X (the same product, so the same bits)
            pred, r2 = model.predict_scaled(Z)  # r2: each answer's squared K-th-neighbour radius
            uhat = pred.y
            if active:
                probe = np.clip(block.y[sl] + cfg.step_rad * uhat, arm.lower, arm.upper)
                score = _cos_rows(body.fk_many(cfg.side, probe) - block.s0[sl], X[:, arm.n :])
            else:
                score = np.sqrt(np.einsum("mn,mn->m", uhat - u, uhat - u))
            stale = np.zeros(m, dtype=bool)
        n_before = n
        for j in range(m):
            candidates += 1
            if active and n >= K:
                win_candidates += 1
                if win_candidates == _ACCEPT_WINDOW:
                    # Acceptance falls roughly as 1/n once the map is good at eps; a finer threshold keeps
                    # large maps affordable and still stores only where the map errs the most.
                    if win_stored < cfg.min_acceptance * _ACCEPT_WINDOW and eps_deg > _EPS_SENSORY_FLOOR_DEG:
                        eps_deg = max(_EPS_SENSORY_FLOOR_DEG, eps_deg * _EPS_SENSORY_SHRINK)
                        cos_eps = math.cos(math.radians(eps_deg))
                    win_candidates = win_stored = 0
            if not valid[j]:
                invalid += 1
                continue
            if n < K:
                add = True
            else:
                s = score[j]
                if stale[j]:
                    recomputed += 1
                    uh = model.predict_scaled(Z[j : j + 1])[0].y
                    if active:
                        q1 = np.clip(block.y[pos + j] + cfg.step_rad * uh[0], arm.lower, arm.upper)
                        s = _cos_rows((body.fk(cfg.side, q1) - block.s0[pos + j])[None], X[j : j + 1, arm.n :])[0]
                    else:
                        s = float(np.sqrt(np.sum((uh[0] - u[j]) ** 2)))
                if active:
                    add = s < cos_eps
                else:
                    add = s > max(cfg.eps_min, cfg.eps_start * math.sqrt(max(0.0, 1.0 - n / p)))
            if not add:
                continue
            model.insert(X[j], u[j], float(g[j]))
            stored_at[n] = candidates
            n += 1
            if batched:
                win_stored += 1
            if batched and j + 1 < m:
                # Answers of later candidates in this chunk change only if the new sample lies within their
                # K-th neighbour radius; those are recomputed at their turn.
                diff = Z[j + 1 :] - Z[j]
                stale[j + 1 :] |= np.einsum("mi,mi->m", diff, diff) <= r2[j + 1 :] * (1.0 + _STALE_SLACK)
            if n == p:
                break
        pos += m
        recent = 0.5 * recent + 0.5 * (n - n_before) / m
        if progress is not None:
            progress(n, p)
    seconds = time.perf_counter() - t0
    if n == 0:
        raise InputError(character.name, f"learning stored no sample in {candidates} candidates")
    model.compact()
    # What the arm sensed at each stored posture (its body schema, pipeline/sim/body_schema.py): the same
    # forward kinematics that gave the sample its hand direction, kept for the orientation and swivel tasks.
    P, R, SW = arm_sensors(body, cfg.side).sense_many(np.asarray(model.X_[:, : arm.n]))
    model.extra_["senses"] = sensed_rows(P, R, SW)
    t1 = time.perf_counter()
    quality = map_quality(model, body, cfg.side)
    quality_seconds = time.perf_counter() - t1
    stats = {
        "learner": cfg.learner,
        "side": cfg.side,
        "samples": n,
        "samples_requested": p,
        "candidates": candidates,
        "invalid_candidates": invalid,
        "acceptance": n / candidates,
        "acceptance_trace": _acceptance_trace(stored_at[:n]),
        "recomputed": recomputed,
        "seconds": seconds,
        "samples_per_s": n / seconds if seconds > 0 else 0.0,
        "candidates_per_s": candidates / seconds if seconds > 0 else 0.0,
        "bytes_per_sample": model.nbytes_per_sample(),
        "quality": quality,
        "quality_seconds": quality_seconds,
        "eps_sensory_final_deg": eps_deg if active else None,
        "stopped_early": n < p,
        "warnings": warnings,
    }
    return model, stats


def _acceptance_trace(stored_at: np.ndarray) -> list[list[float]]:
    """``[[samples stored at the bin's end, acceptance within the bin], ...]`` over equal bins of samples."""
    n = stored_at.shape[0]
    edges = np.unique(np.linspace(0, n, _ACCEPTANCE_BINS + 1).round().astype(np.int64))
    out = []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        before = int(stored_at[a - 1]) if a > 0 else 0
        out.append([int(b), float((b - a) / max(1, int(stored_at[b - 1]) - before))])
    return out


def map_quality(
    model: GRNNRegressor,
    character: Character,
    side: str,
    *,
    map_side: str | None = None,
    pairs: int = QUALITY_PAIRS,
    seed: int = QUALITY_SEED,
    step: float = QUALITY_STEP,
) -> dict[str, float]:
    """The map's produced-vs-desired hand direction on held-out pairs (dsmc.md §3.7, §6.4).

    For ``pairs`` seeded postures q (uniform in the ``side`` arm's limits) and directions d (uniform on
    the sphere), the arm steps by ``step`` rad along the map's answer (clipped at the limits, as the
    controller would) and the angle between the exact-FK hand displacement and d is measured.

    Args:
        model: a map over [q (rad), ds (unit)].
        character: the character whose ``side`` arm moves.
        side: the arm that moves.
        map_side: the arm the map was learned on (default ``side``); a different one is queried with the
            direction mirrored (:func:`mirror_direction`) and its posture by the character's mirror signs
            (:func:`mirror_coordinates`), and its answer mirrored back.

    Returns:
        ``pairs``, ``median_deg``, ``p90_deg``, ``frac_over_90`` (the fraction of answers that move the hand
        more than 90 deg away from d), ``confidence_median`` (R-bar, §3.6) and ``fallback_frac``.
    """
    arm = character.arm(side)
    rng = np.random.default_rng(seed)
    q = rng.uniform(arm.lower, arm.upper, (pairs, arm.n))
    d = unit_rows(rng.standard_normal((pairs, 3)))
    signs = mirror_coordinates(character, side, map_side or side)
    pred = model.predict_full(np.hstack([q * signs, mirror_direction(side, map_side or side, d)]))
    q1 = np.clip(q + step * pred.y * signs, arm.lower, arm.upper)
    s = character.fk_many(side, np.vstack([q, q1]))
    cos = np.clip(_cos_rows(s[pairs:] - s[:pairs], d), -1.0, 1.0)
    angle = np.degrees(np.arccos(cos))
    return {
        "pairs": int(pairs),
        "median_deg": float(np.median(angle)),
        "p90_deg": float(np.percentile(angle, 90)),
        "frac_over_90": float(np.mean(angle > 90.0)),
        "confidence_median": float(np.median(pred.confidence)),
        "fallback_frac": float(np.mean(pred.fallback)),
    }


# ---------------------------------------------------------------------------------------------
# The model cache
# ---------------------------------------------------------------------------------------------


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return [_jsonable(x) for x in v.tolist()]
    if isinstance(v, np.generic):
        return v.item()
    return v


def character_identity(character: Character) -> dict[str, Any]:
    """What makes one character's map another's: its resolved spec, model file and arm kinematics.

    The spec (built-in parameters, or the model file's name and sha256 for a bring-your-own model) says
    what was asked for; each arm's DoF names, limits (rad, to 1e-12) and the FK of 8 fixed postures (m,
    to 1e-9, from the neutral state) say what the code built from it, so a change to the builder changes
    the identity even when the YAML did not.
    """
    spec = _jsonable(dataclasses.asdict(character.spec))
    ident: dict[str, Any] = {"spec": spec}
    if character.spec.model is not None:
        model = Path(character.spec.model)
        spec["model"] = model.name  # where the file lives is not what it is
        try:
            ident["model_sha256"] = hashlib.sha256(model.read_bytes()).hexdigest()
        except OSError as exc:
            raise InputError(model, f"cannot read the character's model file ({exc})") from None
    body = character.clone()
    body.reset()
    arms = {}
    for side in body.sides:
        arm = body.arm(side)
        frac = np.random.default_rng(0).random((8, arm.n))
        pts = body.fk_many(side, arm.lower + frac * (arm.upper - arm.lower))
        arms[side] = {
            "dofs": list(arm.dof_names),
            "lower": [round(float(x), 12) for x in arm.lower],
            "upper": [round(float(x), 12) for x in arm.upper],
            "fk": [round(float(x), 9) for x in pts.ravel()],
        }
    ident["arms"] = arms
    return ident


def model_key(character: Character, cfg: LearnConfig) -> str:
    """16 hex digits of sha256 over the character's identity, the learner settings (seed included) and the
    code version of the files that shape a map (:data:`MAP_SOURCES`): the map's cache key."""
    payload = {
        "character": character_identity(character),
        "learn": dataclasses.asdict(cfg),
        "code_version": code_version(MAP_SOURCES),
    }
    blob = json.dumps(payload, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def default_models_dir() -> Path:
    """``data/models`` of the source tree when running from a checkout, else the per-user cache folder
    (``$XDG_CACHE_HOME/dsmc/models``, default ``~/.cache/dsmc/models``)."""
    root = Path(pipeline.__file__).resolve().parent.parent
    if (root / "pyproject.toml").is_file():
        return root / "data" / "models"
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "dsmc" / "models"


def model_path(character: Character, cfg: LearnConfig, models_dir: str | Path | None = None) -> Path:
    """``<dir>/<character>-<learner>-p<samples>-s<seed>-<key>.npz`` (the JSON sidecar: the same with .json)."""
    d = Path(models_dir) if models_dir is not None else default_models_dir()
    key = model_key(character, cfg)
    return d / f"{character.name}-{cfg.learner}-p{cfg.samples}-s{cfg.seed}-{key}.npz"


def load_or_learn(
    character: Character,
    cfg: LearnConfig,
    models_dir: str | Path | None = None,
    force: bool = False,
    progress: Progress | None = None,
) -> tuple[GRNNRegressor, dict[str, Any]]:
    """The map for this character and these settings: from the cache if it holds it, else learned and cached.

    The map is ``<dir>/<character>-<learner>-p<samples>-s<seed>-<key>.npz`` (:func:`model_path`) with a
    JSON sidecar of the same name holding the stats, both written atomically. A cached file is loaded with
    ``expect={"key": key, "character": name}``, so a file made for another character or other settings is
    refused (SchemaError) instead of used; ``force`` relearns and overwrites it.

    Args:
        character: the character (its ``cfg.side`` arm is learned).
        cfg: the learner settings.
        models_dir: the cache folder (default :func:`default_models_dir`).
        force: relearn even if the cache holds the map.
        progress: passed to :func:`learn_map`.

    Returns:
        ``(model, info)``; info: ``path``, ``sidecar``, ``key``, ``cached`` (bool), ``learn_seconds`` (spent
        learning in this call: 0 when cached), ``original_learn_seconds`` (when the map was learned),
        ``side`` (the arm it was learned on) and ``stats`` (see :func:`learn_map`).
    """
    check_config(character, cfg)
    path = model_path(character, cfg, models_dir)
    key = path.stem.rsplit("-", 1)[1]
    sidecar = path.with_suffix(".json")
    warnings: list[str] = []
    if path.exists() and not force:
        try:
            model = load_cached_map(path, character, cfg, key)
        except SchemaError as exc:
            # A cache entry, never a user's file: refused, never used, and relearned into place.
            warnings.append(f"{path.name}: refused the cached map ({exc.reason}); relearning it")
        else:
            meta = model.meta_
            if _sidecar_differs(sidecar, meta):
                warnings.append(f"{sidecar.name}: missing or not the map's own stats; rewritten from the map")
                _write_sidecar(sidecar, meta)
            stats = meta["stats"]
            return model, {
                "path": str(path), "sidecar": str(sidecar), "key": key, "cached": True, "learn_seconds": 0.0,
                "original_learn_seconds": float(stats["seconds"]), "side": meta["side"], "stats": stats,
                "warnings": warnings,
            }
    model, stats = learn_map(character, cfg, progress)
    meta = {
        "key": key,
        "character": character.name,
        "side": cfg.side,
        "dof_names": list(character.arm(cfg.side).dof_names),
        "learn": dataclasses.asdict(cfg),
        "release": pipeline.__version__,
        "code_version": code_version(MAP_SOURCES),
        "stats": stats,
    }
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        model.save(path, meta)
        _write_sidecar(sidecar, meta)
    except OSError as exc:
        raise InputError(path.parent, f"cannot write the learned map ({exc})") from None
    return model, {
        "path": str(path), "sidecar": str(sidecar), "key": key, "cached": False,
        "learn_seconds": float(stats["seconds"]), "original_learn_seconds": float(stats["seconds"]),
        "side": cfg.side, "stats": stats, "warnings": warnings,
    }


def load_cached_map(path: Path, character: Character, cfg: LearnConfig, key: str | None = None) -> GRNNRegressor:
    """Read a learned map and check that it is this character's and these settings' (SchemaError if not).

    Beyond :meth:`GRNNRegressor.load` (zip CRCs, no pickle, schema and version, array shapes and
    finiteness against the header), the caller metadata must carry this cache key and character name,
    the learned side and its DoF names, and stats with a number of seconds; the map's joint-state width
    must be the arm's DoF count, and it must carry the body schema (``extra_["senses"]``, one row of
    :data:`pipeline.sim.body_schema.SENSE_WIDTH` per sample, finite but for the swivel).
    """
    key = key if key is not None else model_key(character, cfg)
    if path.is_dir() or not path.exists():
        raise SchemaError(path, "not a file")
    model = GRNNRegressor.load(path, expect={"key": key, "character": character.name, "side": cfg.side})
    meta = model.meta_
    arm = character.arm(cfg.side)
    stats = meta.get("stats")
    if not isinstance(stats, dict) or not isinstance(stats.get("seconds"), (int, float)):
        raise SchemaError(path, "the model carries no learning stats")
    if meta.get("dof_names") != list(arm.dof_names) or model.n_state_ != arm.n:
        raise SchemaError(path, f"made for another arm (DoFs {meta.get('dof_names')!r}, {model.n_state_} joint angles; "
                                f"this {cfg.side} arm has {list(arm.dof_names)})")
    senses = model.extra_.get("senses")
    if senses is None or senses.shape != (model.n_samples_, SENSE_WIDTH) or not np.isfinite(senses[:, :12]).all():
        raise SchemaError(path, "the map carries no valid body schema (what the arm sensed at each sample)")
    return model


def _sidecar_differs(sidecar: Path, meta: dict[str, Any]) -> bool:
    """The JSON sidecar is informative only (the map's own header is what counts): True where it is
    missing, unreadable or says something else, so that it is rewritten."""
    try:
        return json.loads(sidecar.read_text(encoding="utf-8")) != json.loads(json.dumps(meta, allow_nan=False))
    except (OSError, ValueError):
        return True


def _write_sidecar(path: Path, meta: dict[str, Any]) -> None:
    write_bytes_atomic(path, (json.dumps(meta, indent=2, allow_nan=False) + "\n").encode("utf-8"))


# ---------------------------------------------------------------------------------------------
# The learned dynamics (track.dynamics = learned | pid), cached like the map
# ---------------------------------------------------------------------------------------------

DYNAMICS_SOURCES = ("learn.py", "canonical", "sim", "characters")
"""The package files that shape a learned dynamics model (the babbling and its regression live in sim/)."""


def dynamics_key(character: Character) -> str:
    """16 hex digits of sha256 over the character's identity, the babbling's settings and the code version of
    :data:`DYNAMICS_SOURCES`: the learned dynamics' cache key."""
    from pipeline.sim.dynamics import babbling_settings

    payload = {"character": character_identity(character), "babbling": babbling_settings(),
               "code_version": code_version(DYNAMICS_SOURCES)}
    blob = json.dumps(payload, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def dynamics_path(character: Character, models_dir: str | Path | None = None) -> Path:
    """``<dir>/<character>-dynamics-<key>.npz`` (the JSON sidecar: the same with .json)."""
    d = Path(models_dir) if models_dir is not None else default_models_dir()
    return d / f"{character.name}-dynamics-{dynamics_key(character)}.npz"


def load_or_learn_dynamics(character: Character, models_dir: str | Path | None = None, force: bool = False,
                           progress: Progress | None = None):
    """The character's learned dynamics (:mod:`pipeline.sim.dynamics`): from the cache if it holds them, else
    babbled, learned and cached (``.npz`` + JSON sidecar, written atomically), as :func:`load_or_learn` does
    the map: a cached file of another key or character, or a damaged one, is refused with a warning and
    relearned into place; ``force`` relearns.

    Returns ``(model, info)``; info: ``path``, ``key``, ``cached``, ``learn_seconds`` (spent in this call: 0 when
    cached; process CPU time), ``original_learn_seconds``, ``stats`` (:func:`pipeline.sim.dynamics.babble`'s)
    and ``warnings``.
    """
    from pipeline.sim.dynamics import LearnedDynamics, babble

    path = dynamics_path(character, models_dir)
    key = path.stem.rsplit("-", 1)[1]
    sidecar = path.with_suffix(".json")
    warnings: list[str] = []
    if path.exists() and not force:
        try:
            model = LearnedDynamics.load(path, expect={"key": key, "character": character.name})
            if model.n_dofs != character.n_dofs or not isinstance(model.meta.get("stats", {}).get("seconds"), (int, float)):
                raise SchemaError(path, f"made for {model.n_dofs} DoFs (this character has {character.n_dofs}) or without stats")
        except SchemaError as exc:
            warnings.append(f"{path.name}: refused the cached dynamics ({exc.reason}); relearning them")
        else:
            if _sidecar_differs(sidecar, model.meta):
                _write_sidecar(sidecar, model.meta)
            stats = model.meta["stats"]
            return model, {"path": str(path), "key": key, "cached": True, "learn_seconds": 0.0,
                           "original_learn_seconds": float(stats["seconds"]), "stats": stats, "warnings": warnings}
    model, stats = babble(character, progress=progress)
    model.meta = {"key": key, "character": character.name, "release": pipeline.__version__,
                  "code_version": code_version(DYNAMICS_SOURCES), "stats": _jsonable(stats)}
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        model.save(path)
        _write_sidecar(sidecar, model.meta)
    except OSError as exc:
        raise InputError(path.parent, f"cannot write the learned dynamics ({exc})") from None
    return model, {"path": str(path), "key": key, "cached": False, "learn_seconds": float(stats["seconds"]),
                   "original_learn_seconds": float(stats["seconds"]), "stats": model.meta["stats"], "warnings": warnings}
