"""Captions of synthetic frames written from the world's truth, and their word-level tokens for a SigLIP text tower.

A frame of a synthetic recording is replayed (:class:`jaxadapter.backbones.truth.ReplayStream`) and described
by a fixed template grammar, one clause per :data:`FACETS` entry, joined with ``,``::

    crosshair on iron ore within reach , oak log to the right , wall ahead , inventory closed ,
    holding torch in slot 2 , looking down , mostly stone in view

========== =====================================================================================================
facet      clause (from the replayed ray hits and world state)
========== =====================================================================================================
crosshair  ``crosshair on K within reach`` / ``crosshair on K out of reach`` (the block face under the crosshair,
           :func:`~jaxadapter.backbones.truth.crosshair_kind`; reach as ``rays.crosshair``), ``crosshair on
           nothing`` (floor, sky or fog)
target     ``K to the left`` / ``... ahead`` / ``... to the right``: the nearest log or ore within 12 blocks and
           its screen third (:func:`~jaxadapter.backbones.truth.frame_labels`' ``truth_target``); ``no log or
           ore in view``
wall       ``wall ahead`` (a hit within 1.5 blocks in the 16 centre columns: ``truth_wall``) / ``open ahead``
gui        ``inventory open`` / ``inventory closed``
hotbar     ``holding ITEM in slot N`` (the selected hotbar slot, 1-9, and the item in it) / ``empty hand in slot N``
pitch      ``looking down`` (pitch > 15 degrees), ``looking up`` (< -15), ``looking straight``
view       ``mostly K in view``: the kind most render columns end in (fog: nothing within view distance)
========== =====================================================================================================

Block kinds and items are written as words (``oak_log`` -> ``oak log``). Every word any caption can hold is
in the fixed vocabulary :data:`VOCAB` (sorted, after the special tokens), so an id means the same word in
every run. The special ids follow SigLIP2's Gemma tokenizer: ``<pad>`` 0, ``<eos>`` 1, ``<bos>`` 2,
``<unk>`` 3 (``<bos>`` is never written). :func:`tokenize` does what SigLIP's processor does with
``padding="max_length"``: the words, ``<eos>``, then ``<pad>`` up to ``max_length`` on the right, so the
tower's pooled LAST position is a pad token (an eos when a caption fills every position), as SigLIP is
trained and used; no attention mask. A text too long for ``max_length`` is refused rather than cut.
"""

from __future__ import annotations

import math

import numpy as np

from ..backbones import truth as T
from ..data import synthetic as S
from ..errors import JaxAdapterError

FACETS = ("crosshair", "target", "wall", "gui", "hotbar", "pitch", "view")
PITCH_DEG = 15.0  # beyond it a frame is "looking down" / "looking up" (Minecraft's pitch: positive is down)
SPECIALS = ("<pad>", "<eos>", "<bos>", "<unk>")
PAD, EOS, BOS, UNK = range(4)


class CaptionError(JaxAdapterError, ValueError):
    """A text cannot be tokenised as asked (too long for the text tower's positions)."""


def _words(name: str) -> list[str]:
    return name.split("_")


def _grammar_words() -> list[str]:
    fixed = ("crosshair on nothing within out of reach , no log or ore in view to the left ahead right wall open "
             "inventory closed holding empty hand slot looking down up straight mostly fog").split()
    kinds = [w for k in T.KINDS for w in _words(k)]
    items = [w for item in S.ITEM_COLOURS for w in _words(item)]
    return fixed + kinds + items + [str(i) for i in range(1, 10)]


#: The word-level vocabulary: :data:`SPECIALS`, then every word of the grammar, sorted.
VOCAB = SPECIALS + tuple(sorted(set(_grammar_words()) - set(SPECIALS)))
WORD_ID = {w: i for i, w in enumerate(VOCAB)}


def _kind(k: int) -> str:
    return " ".join(_words(T.KINDS[k]))


def describe(world: S.World, rays: S.Rays) -> dict[str, str]:
    """The clause of every :data:`FACETS` entry for one observed frame (world state and ray hits before its action)."""
    labels = T.frame_labels(world, rays)
    cross = labels["truth_crosshair"]
    if cross == 0:
        crosshair = "crosshair on nothing"
    else:
        crosshair = f"crosshair on {_kind(cross)} {'within' if labels['truth_reach'] else 'out of'} reach"
    ok = np.isin(rays.block, S.TARGETS) & (rays.dist < T.TARGET_DIST)
    if ok.any():  # the same column frame_labels picks: the nearest such hit
        col = int(np.flatnonzero(ok)[np.argmin(rays.dist[ok])])
        where = ("to the left", "ahead", "to the right")[labels["truth_target"] - 1]
        target = f"{_kind(int(rays.block[col]))} {where}"
    else:
        target = "no log or ore in view"
    held = world.inventory[world.hotbar]
    item = f"holding {' '.join(_words(held[0]))}" if held is not None else "empty hand"
    pitch = "looking down" if world.pitch > PITCH_DEG else "looking up" if world.pitch < -PITCH_DEG else "looking straight"
    view = np.bincount(T.column_kinds(rays), minlength=len(T.KINDS)).argmax()
    return {
        "crosshair": crosshair,
        "target": target,
        "wall": "wall ahead" if labels["truth_wall"] else "open ahead",
        "gui": "inventory open" if world.gui_open else "inventory closed",
        "hotbar": f"{item} in slot {world.hotbar + 1}",
        "pitch": pitch,
        "view": f"mostly {_kind(int(view))} in view",
    }


def caption(world: S.World, rays: S.Rays, facets: tuple[str, ...] = FACETS) -> str:
    """The caption of one observed frame: the clauses of ``facets`` (in :data:`FACETS` order) joined by ``,``."""
    unknown = [f for f in facets if f not in FACETS]
    if unknown:
        raise CaptionError(f"unknown caption facet {unknown[0]!r} (known: {', '.join(FACETS)})")
    clauses = describe(world, rays)
    return " , ".join(clauses[f] for f in FACETS if f in facets)


def max_tokens(facets: tuple[str, ...] = FACETS) -> int:
    """The most tokens (words and ``<eos>``) a caption of ``facets`` can take: the longest clause of each facet."""
    longest = {"crosshair": "crosshair on diamond ore out of reach", "target": "no log or ore in view",
               "wall": "open ahead", "gui": "inventory closed", "hotbar": "holding wooden pickaxe in slot 9",
               "pitch": "looking straight", "view": "mostly diamond ore in view"}
    clauses = [len(longest[f].split()) for f in FACETS if f in facets]
    return sum(clauses) + max(len(clauses) - 1, 0) + 1


def tokenize(texts, max_length: int, vocab: tuple[str, ...] = VOCAB) -> np.ndarray:
    """int32 ``[B, max_length]``: each text's words (lowercased, split on whitespace; a word outside ``vocab`` is
    ``<unk>``), ``<eos>``, then ``<pad>`` to ``max_length`` (SigLIP's ``padding="max_length"``). A text of more than
    ``max_length - 1`` words raises :class:`CaptionError` naming it."""
    if isinstance(texts, str):
        texts = [texts]
    ids = {w: i for i, w in enumerate(vocab)}
    out = np.full((len(texts), max_length), vocab.index("<pad>"), np.int32)
    eos = vocab.index("<eos>")
    unk = vocab.index("<unk>")
    for b, text in enumerate(texts):
        words = text.lower().split()
        if len(words) + 1 > max_length:
            raise CaptionError(f"caption {text!r}: {len(words)} words and <eos> do not fit in {max_length} tokens "
                               f"(the text tower's max_position_embeddings)")
        out[b, : len(words)] = [ids.get(w, unk) for w in words]
        out[b, len(words)] = eos
    return out


def unknown_words(text: str, vocab: tuple[str, ...] = VOCAB) -> list[str]:
    """The words of ``text`` that :func:`tokenize` would write as ``<unk>``."""
    known = set(vocab)
    return [w for w in text.lower().split() if w not in known]


def replay_captions(origin: S.Origin, frames, facets: tuple[str, ...] = FACETS) -> list[str]:
    """The captions of simulation frames ``frames`` (increasing, relative to the recording's first frame) of the
    recording whose simulation is ``origin``, from an exact replay (no pixels)."""
    replay = T.ReplayStream(origin)
    return [replay.at(origin.first_frame + int(f), lambda sim: caption(sim.world, sim.rays, facets)) for f in frames]


def recall_chance(matches: np.ndarray, n: int, k: int) -> np.ndarray:
    """The chance that ``k`` of ``n`` items drawn at random hold at least one of ``matches`` right ones (per query):
    ``1 - C(n - m, k) / C(n, k)``."""
    k = min(k, n)
    return np.array([1.0 - math.comb(n - int(m), k) / math.comb(n, k) for m in np.asarray(matches)])


__all__ = ["FACETS", "VOCAB", "WORD_ID", "PAD", "EOS", "BOS", "UNK", "CaptionError", "describe", "caption", "max_tokens",
           "tokenize", "unknown_words", "replay_captions", "recall_chance"]
