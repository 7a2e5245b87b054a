"""The floor: the scripted player's own action distribution at each validation target, scored as a run is.

On synthetic recordings (:mod:`jaxadapter.data.synthetic`, whose ``synthetic.json`` names the simulation
behind each recording: :func:`jaxadapter.data.synthetic.origins`) the player that made the data can be
asked again. Each validation episode is replayed once (``render=False``: the player sees the same ray hits
without pixels); at every frame that is a window's target, the :class:`~jaxadapter.data.synthetic.Simulation`
is copied (``copy.deepcopy`` after ``observe``, the world and its ray hits shared, the random stream replaced
by a fresh one) and the copy's player decides ``k`` times. Each drawn intent becomes the jsonl line the
recorder would write (:func:`jaxadapter.data.synthetic.record_line`) and then VPT's classes through the
reader's own per-line conversion (:func:`jaxadapter.data.contractor.convert_line`, from the same line context:
the stuck attack and the previous ``hotbar`` field), so a draw is what the reader would have made of that
decision. Where the reader drops null lines, the null draws are dropped too: a target row is never null, so
the floor is the player's distribution *given* that it did something.

The distribution of each head is the draws' counts plus one pseudo-draw spread as the training-set prior
(:func:`jaxadapter.data.sampling.prior_log_probs`): ``p(c) = (n_c + prior(c)) / (n + 1)`` (the camera head over
the camera-on draws); its MAE (the binary marginals of the two heads) and the accuracy of its argmax are
scored with :func:`jaxadapter.training.baselines.score` like every baseline, overall and on the change steps.
Its CE is not the plug-in ``-log p(target)`` of those counts, which finite draws bias *up* (Jensen: the demo's
floor read 0.35 nats at 256 draws and 0.31 at 2048): with ``k`` of ``n`` draws hitting the target,
``sum_{j=1..n-k} (1/j) C(n-k, j) / C(n, j)`` is an unbiased estimate of ``sum_{j=1..n} (1-p)^j / j``, which
is ``-log p`` less a tail that is never negative, so the estimate is low only where ``p`` is below about
``1/n`` and the floor stays a lower bound in expectation (:func:`neg_log_p`; a head with no draw falls back to
the prior). ``val_ce_se`` / ``val_ce_change_se`` are the Monte Carlo standard errors of those CEs (a bootstrap
over each target's draws); ``val_ce_plugin`` / ``val_ce_change_plugin`` the smoothed plug-in CEs, for reference.

What it is: a lower bound that knows the player's hidden plan and timers (its mode, target, turn and sprint
counters, the keys it holds for a few more frames), which no model of the frames and past actions can
know; what is left is the player's own randomness. It is absent, with the reason, where the validation
recordings have no simulation behind them (real data).

The draws are kept in ``<cache root>/oracle/<key>.npz`` (the folder that holds the feature caches), keyed by
the simulations, the target frames, ``k`` and the reader options, so a warm run does not draw again.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import pickle
import time
from pathlib import Path

import numpy as np

from ..actions import CAMERA_ON_TABLE
from ..binary import binary_marginals_numpy
from ..data import contractor, sampling, synthetic
from ..utils import atomic_write_bytes
from .baselines import score

K_DRAWS = 256  # per target (the module docstring says what the CE's estimate leaves out)
PRIOR_DRAWS = 1.0  # pseudo-draws spread as the training prior (the smoothing)
BOOTSTRAP = 50  # resamples of the draws for the standard errors
FORMAT = "jaxadapter.oracle/1"


@dataclasses.dataclass(frozen=True)
class Draws:
    """The player's decisions at ``N`` targets: ``button [N, K]``, ``camera [N, K]`` (the classes the reader
    makes of each drawn line), ``kept [N, K]`` (not a null line the reader would drop), and the recorded
    decision's classes ``real_button [N]``, ``real_camera [N]`` (the replay's; checked against the targets)."""

    button: np.ndarray
    camera: np.ndarray
    kept: np.ndarray
    real_button: np.ndarray
    real_camera: np.ndarray


def _decisions(sim, k: int, rng: np.random.Generator) -> list:
    """``k`` decisions of ``sim.player`` from its state at the frame last observed, each by a copy of the player
    whose random stream is ``rng`` (the copies draw from it in turn, so the draws are independent). The player
    is pickled once and unpickled per draw (a tenth of ``copy.deepcopy``'s time); ``decide`` reads the world and
    its ray hits and changes only the player and its stream (the recording check of :func:`evaluate` fails should
    a decision ever change the world)."""
    player = sim.player
    own = player.rng
    player.rng = None
    try:
        blob = pickle.dumps(player, protocol=pickle.HIGHEST_PROTOCOL)
    finally:
        player.rng = own
    out = []
    for _ in range(k):
        twin = pickle.loads(blob)
        twin.rng = rng
        out.append(twin.decide(sim.world, sim.rays))
    return out


_READER = contractor.ReaderOptions()


def draw(sim, starts, frames, k: int, options: contractor.ReaderOptions = _READER, seed=(0,)) -> Draws:
    """Replay ``sim`` (a fresh :class:`~jaxadapter.data.synthetic.Simulation` or one with its interface) and draw
    its player's decision ``k`` times at each of ``frames`` (simulation frames, any order; the rows of the result
    follow it). ``starts``: the simulation frames where a recording file begins (the reader's line context
    restarts there; the first must be <= every frame). ``seed``: the draws' random streams are
    ``default_rng([*seed, frame])``, one per target, so a target's draws do not depend on the others."""
    frames = np.asarray(frames, np.int64)
    starts = sorted(int(s) for s in starts)
    if frames.size == 0:
        e = np.zeros((0, k), np.int64)
        return Draws(e, e.copy(), np.zeros((0, k), bool), np.zeros(0, np.int64), np.zeros(0, np.int64))
    if not starts or starts[0] > frames.min():
        raise ValueError(f"a target frame ({frames.min()}) comes before the first recording start ({starts[:1]})")
    wanted = set(frames.tolist())
    last = int(frames.max())
    stuck = sim.player.stuck_attack
    prev = synthetic.Intent()
    context = None
    b_rows, c_rows, null_rows = {}, {}, {}  # frame -> [k, 20] buttons, [k, 2] camera, [k] json null
    real: dict[int, contractor.LineAction] = {}
    restart = set(starts)
    for i in range(last + 1):
        _, state = sim.observe(render=False)
        if i in restart:
            context = contractor.LineContext()
        if i in wanted:
            seen: dict = {}  # intent -> its converted line: most draws repeat a few decisions
            acts = []
            for it in _decisions(sim, k, np.random.default_rng([*map(int, seed), i])):
                key = (it.keys, it.buttons, it.dx, it.dy, it.wheel)
                if key not in seen:
                    line, _ = synthetic.record_line(it, prev, stuck, i, sim.world, state)
                    seen[key] = contractor.convert_line(line, copy.copy(context), options)
                acts.append(seen[key])
            b_rows[i] = np.stack([a.buttons for a in acts])
            c_rows[i] = np.array([a.camera for a in acts], np.float64)
            null_rows[i] = np.array([a.json_null for a in acts], bool)
        it = sim.decide()
        line, stuck_after = synthetic.record_line(it, prev, stuck, i, sim.world, state)
        if context is not None:
            act = contractor.convert_line(line, context, options)
            if i in wanted:
                real[i] = act
        sim.step(it)
        prev, stuck = it, stuck_after
    order = frames.tolist()
    _, bc, cc, policy_null = contractor.action_classes(np.concatenate([b_rows[f] for f in order]),
                                                       np.concatenate([c_rows[f] for f in order]))
    null = np.concatenate([null_rows[f] for f in order]) | policy_null
    _, rb, rc, _ = contractor.action_classes(np.stack([real[f].buttons for f in order]),
                                             np.array([real[f].camera for f in order], np.float64))
    n = frames.size
    kept = ~null if options.drop_null else np.ones_like(null)
    return Draws(bc.reshape(n, k), cc.reshape(n, k), kept.reshape(n, k), rb, rc)


def distributions(draws: Draws, log_prior_b, log_prior_c, prior_draws: float = PRIOR_DRAWS, weight=None):
    """``(log p_button [N, 8641], log p_camera [N, 121])``: each target's draw counts plus ``prior_draws``
    pseudo-draws spread as the prior (module docstring); ``weight [N, K]``: the draws' multiplicities (a
    bootstrap's), default 1."""
    pb, pc = np.exp(np.asarray(log_prior_b, np.float64)), np.exp(np.asarray(log_prior_c, np.float64))
    n, k = draws.button.shape
    w = draws.kept.astype(np.float64) * (1.0 if weight is None else weight)
    w_on = w * CAMERA_ON_TABLE[draws.button]
    rows = np.repeat(np.arange(n), k)
    cb = np.zeros((n, pb.size))
    np.add.at(cb, (rows, draws.button.ravel()), w.ravel())
    cc = np.zeros((n, pc.size))
    np.add.at(cc, (rows, draws.camera.ravel()), w_on.ravel())
    cb += prior_draws * pb
    cc += prior_draws * pc
    return (np.log(cb) - np.log(cb.sum(1, keepdims=True)), np.log(cc) - np.log(cc.sum(1, keepdims=True)))


def neg_log_p(n, k) -> np.ndarray:
    """Per target, the estimate of ``-log p`` from ``k [N]`` hits in ``n [N]`` draws (integers, ``k <= n``):
    ``sum_{j=1..n-k} (1/j) prod_{i<j} (n-k-i) / (n-i)``, unbiased for ``sum_{j=1..n} (1-p)^j / j`` (module
    docstring); 0 where every draw hit."""
    n, k = np.asarray(n, np.float64), np.asarray(k, np.float64)
    out, term = np.zeros_like(n), np.ones_like(n)
    for j in range(1, int((n - k).max(initial=0)) + 1):
        term = term * np.clip(n - k - (j - 1), 0, None) / np.maximum(n - (j - 1), 1)
        out += term / j
    return out


def _target_ce(draws: Draws, val, pb, pc, prior_draws: float, weight, plugin: bool = False):
    """Per-window ``(ce_b, ce_c)`` at the targets only (what the bootstrap needs): :func:`neg_log_p` of the
    target's hits (the smoothed distribution's where a head has no draw), or with ``plugin`` the smoothed
    distribution's own ``-log p``."""
    tb, tc = val.target_button.astype(np.int64), val.target_camera.astype(np.int64)
    on = CAMERA_ON_TABLE[tb]
    w = draws.kept * weight
    w_on = w * CAMERA_ON_TABLE[draws.button]
    hit_b = (w * (draws.button == tb[:, None])).sum(1)
    hit_c = (w_on * (draws.camera == tc[:, None])).sum(1)
    n_b, n_c = w.sum(1), w_on.sum(1)
    ce_b = -np.log((hit_b + prior_draws * pb[tb]) / (n_b + prior_draws))
    ce_c = -np.log((hit_c + prior_draws * pc[tc]) / (n_c + prior_draws))
    if not plugin:
        ce_b = np.where(n_b > 0, neg_log_p(n_b, hit_b), ce_b)
        ce_c = np.where(n_c > 0, neg_log_p(n_c, hit_c), ce_c)
    return ce_b, ce_c * on


def score_draws(val: sampling.Windows, draws: Draws, log_prior_b, log_prior_c, prior_draws: float = PRIOR_DRAWS,
                bootstrap: int = BOOTSTRAP, seed: int = 0) -> dict:
    """The ``val_*`` metrics of the floor (:func:`jaxadapter.training.baselines.score`) and ``val_ce_se``,
    ``val_ce_change_se``: the standard deviation of the CEs over ``bootstrap`` resamples of each target's draws."""
    tb, tc = val.target_button.astype(np.int64), val.target_camera.astype(np.int64)
    ce_b, ce_c, pred, hit_b, hit_c = [], [], [], [], []
    for lo in range(0, len(val), 256):  # [256, 8641] float64 at a time
        part = Draws(*(a[lo : lo + 256] for a in dataclasses.astuple(draws)))
        lb, lc = distributions(part, log_prior_b, log_prior_c, prior_draws)
        t_b, t_c = tb[lo : lo + 256], tc[lo : lo + 256]
        ce_b.append(-np.take_along_axis(lb, t_b[:, None], 1)[:, 0])
        ce_c.append(-np.take_along_axis(lc, t_c[:, None], 1)[:, 0] * CAMERA_ON_TABLE[t_b])
        pred.append(binary_marginals_numpy(lb, lc))
        hit_b.append(lb.argmax(1) == t_b)
        hit_c.append(lc.argmax(1) == t_c)
    pb, pc = np.exp(np.asarray(log_prior_b, np.float64)), np.exp(np.asarray(log_prior_c, np.float64))
    ones = np.ones(draws.button.shape)
    plugin = score(val, *(np.concatenate(x) for x in (ce_b, ce_c, pred, hit_b, hit_c)))
    out = score(val, *_target_ce(draws, val, pb, pc, prior_draws, ones), np.concatenate(pred),
                np.concatenate(hit_b), np.concatenate(hit_c))
    out["val_ce_plugin"], out["val_ce_change_plugin"] = plugin["val_ce"], plugin.get("val_ce_change")
    chg = sampling.changed(tb, tc, val.prev_button, val.prev_camera)
    rng = np.random.default_rng(seed)
    n, k = draws.button.shape
    ces = []
    for _ in range(bootstrap):
        weight = rng.multinomial(k, np.full(k, 1.0 / k), size=n).astype(np.float64)  # each draw's multiplicity
        b, c = _target_ce(draws, val, pb, pc, prior_draws, weight)
        ces.append(((b + c).mean(), (b + c)[chg].mean() if chg.any() else np.nan))
    se = np.std(np.array(ces), axis=0, ddof=1) if bootstrap > 1 else (np.nan, np.nan)
    return {**out, "val_ce_se": float(se[0]), "val_ce_change_se": float(se[1]) if chg.any() else None,
            "draws": int(k), "prior_draws": float(prior_draws), "kept_draws": float(draws.kept.mean())}


def _starts(known: dict, o: synthetic.Origin) -> list[int]:
    """The simulation frames where the files of the recording ``o`` begin: its own first frame and every later
    segment start of its episode (a joined recording's files)."""
    return sorted({o.first_frame} | {x.first_frame for x in known.values()
                                     if (x.seed, x.index) == (o.seed, o.index) and x.first_frame > o.first_frame})


def targets(cache, val: sampling.Windows, data_dir) -> tuple[list | None, str | None]:
    """Per validation episode ``(origin, file starts, simulation frames [n], window rows [n])``, or
    ``(None, why)`` where an episode has no simulation behind it or the cache lacks the frame arrays."""
    known = synthetic.origins(data_dir)
    out = []
    for i, ep in enumerate(val.episodes):
        o = known.get(ep.name)
        if o is None:
            why = (f"no {synthetic.ORIGINS} in {data_dir}" if not known else f"{ep.name} is not in {data_dir}/{synthetic.ORIGINS}")
            return None, f"the validation recordings have no simulation behind them ({why}: real data)"
        cached = cache.episode(ep.name)
        frame, segment = cached.array("frame"), cached.array("segment")
        if frame is None:
            return None, f"{cache.dir}: the cache keeps no frame array for {ep.name}"
        rows = np.flatnonzero(val.episode == i)
        pos = val.start[rows] + val.window - 1
        starts = _starts(known, o)
        seg = np.zeros(pos.size, np.int64) if segment is None else np.asarray(segment)[pos].astype(np.int64)
        if seg.max(initial=0) >= len(starts):
            return None, f"{ep.name}: the cache has more segments than {synthetic.ORIGINS} knows"
        out.append((o, starts, np.asarray(starts)[seg] + np.asarray(frame)[pos].astype(np.int64), rows))
    return out, None


def _key(per_episode, k: int, options) -> str:
    h = hashlib.sha256(json.dumps({"format": FORMAT, "k": k, "options": dataclasses.asdict(options),
                                   "episodes": [[o.seed, o.index, o.first_frame, s, f.tolist()]
                                                for o, s, f, _ in per_episode]}).encode())
    return h.hexdigest()[:16]


def _load(path: Path) -> Draws | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            return Draws(*(z[f.name] for f in dataclasses.fields(Draws)))
    except (OSError, ValueError, KeyError):
        return None


def _save(path: Path, draws: Draws) -> None:
    import io

    buf = io.BytesIO()
    np.savez(buf, **dataclasses.asdict(draws))
    atomic_write_bytes(path, buf.getvalue())


def evaluate(cache, train: sampling.Windows, val: sampling.Windows, data_dir=None, options=None, k: int = K_DRAWS,
             store: Path | None = None, simulation=synthetic.Simulation, log=print) -> tuple[dict | None, str | None]:
    """``(the floor's val metrics, None)``, or ``(None, why it is absent)``. ``data_dir`` and ``options`` default
    to the cache's manifest's; ``store``: the folder of the draws' ``.npz`` (default ``<cache>/../oracle``, None
    and no cache folder: not kept); ``simulation(seed, index)`` makes an episode's simulation."""
    manifest = getattr(cache, "manifest", None) or {}
    data_dir = Path(data_dir if data_dir is not None else manifest.get("data_dir") or "")
    if options is None:
        fields = {f.name for f in dataclasses.fields(contractor.ReaderOptions)}
        options = contractor.ReaderOptions(**{k_: v for k_, v in (manifest.get("reader_options") or {}).items()
                                              if k_ in fields})
    per_episode, why = targets(cache, val, data_dir)
    if per_episode is None:
        return None, why
    t0 = time.perf_counter()
    store = Path(store) if store is not None else (Path(cache.dir).parent / "oracle" if getattr(cache, "dir", None) else None)
    path = store / f"{_key(per_episode, k, options)}.npz" if store is not None else None
    draws = _load(path) if path is not None and path.is_file() else None
    cached = draws is not None
    if draws is None:
        parts = [draw(simulation(o.seed, o.index), starts, frames, k, options, (o.seed, o.index))
                 for o, starts, frames, _ in per_episode]
        rows = np.concatenate([r for *_, r in per_episode])
        order = np.argsort(rows)
        draws = Draws(*(np.concatenate(a)[order] for a in zip(*(dataclasses.astuple(p) for p in parts))))
        if path is not None:
            _save(path, draws)
    bad = np.flatnonzero((draws.real_button != val.target_button) | (draws.real_camera != val.target_camera))
    if bad.size:
        return None, (f"the replayed simulation does not give the recorded actions ({bad.size} of {len(val)} validation "
                      f"targets differ): {data_dir} was not written by this version of the synthetic world")
    lb, lc = sampling.prior_log_probs(train.target_button, train.target_camera)
    out = score_draws(val, draws, lb, lc)
    out["seconds"] = time.perf_counter() - t0
    log(f"oracle: the floor from the scripted player's own decisions, {k} draws at each of {len(val)} targets "
        f"({'read from ' + str(path) if cached else 'drawn' + (', kept in ' + str(path) if path else '')}, {out['seconds']:.1f} s): val CE {out['val_ce']:.4f} "
        f"± {out['val_ce_se']:.4f} (Monte Carlo), on change steps {out['val_ce_change']:.4f}")
    return out, None


__all__ = ["Draws", "K_DRAWS", "PRIOR_DRAWS", "distributions", "draw", "evaluate", "neg_log_p", "score_draws", "targets"]
