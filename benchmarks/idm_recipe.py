"""VPT's recipe in the synthetic world: an IDM trained on N labelled episodes labels M unlabelled ones, and the
transformer adapter trained on its labels is compared with one trained on the true labels.

    python benchmarks/idm_recipe.py --out /tmp/recipe [--train 12] [--held-out 12] [--frames 400]
        [--idm-epochs 8] [--adapter-epochs 4] [--seed 0] [--labels sample|argmax] [--hold 4]
        [--tower-epochs 2 | --no-towers]

What it does and writes is :mod:`jaxadapter.recipe`'s: ``OUT/idm`` (the IDM), ``OUT/labelled`` (its labels),
``OUT/runs/{truth,idm}`` (the two adapter runs, validated on the same episodes with their true labels), the
VPT-shaped towers pretrained on the IDM's labels and on the true ones (``OUT/tower-{idm,truth}``, each with its
adapter in ``OUT/runs/tower-*`` beside the random tower's; ``--no-towers`` leaves them out) and
``OUT/recipe.json``; the table is printed. A rerun with the same ``--out`` resumes every stage. The labels are
drawn from the IDM's distribution (``--labels sample``, :func:`jaxadapter.label.draw_labels`) into
``OUT/labelled-sample-holdH-seedS`` (and ``OUT/runs/idm-sample-…``, ``OUT/recipe-sample-….json``); ``--labels
argmax`` (OpenAI's labelling) writes ``OUT/labelled``, ``OUT/runs/idm`` and ``OUT/recipe.json`` beside them, sharing
the world, the IDM and the true-labelled run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jaxadapter.args import at_least, int_at_least, nonneg_int, positive_int, probability  # noqa: E402
from jaxadapter.cli import run  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--train", type=positive_int, default=12, help="labelled episodes the IDM is trained on")
    ap.add_argument("--held-out", type=int_at_least(2), default=12, help="unlabelled episodes it labels")
    ap.add_argument("--frames", type=positive_int, default=400, help="frames per episode")
    ap.add_argument("--idm-epochs", type=positive_int, default=8)
    ap.add_argument("--adapter-epochs", type=positive_int, default=4)
    ap.add_argument("--val-fraction", type=probability, default=0.25,
                    help="of the held-out episodes (by name) that validate both adapter runs")
    ap.add_argument("--seed", type=nonneg_int, default=0)
    ap.add_argument("--labels", default="sample", choices=("sample", "argmax"),
                    help="the IDM's labels: draws from its distribution, or its most likely action (OpenAI's)")
    ap.add_argument("--hold", type=at_least(1.0), default=4.0,
                    help="with --labels sample: frames a head keeps its random number on average")
    ap.add_argument("--tower-epochs", type=positive_int, default=2,
                    help="epochs of behaviour cloning of each VPT-shaped tower (on the IDM's labels, on the true ones)")
    ap.add_argument("--no-towers", action="store_true", help="stop after the two adapter runs (no tower stage)")
    args = ap.parse_args()

    from jaxadapter import recipe  # noqa: E402  (after argparse: --help answers before jax is imported)

    d = recipe.RecipeConfig()
    cfg = dataclasses.replace(d, train=args.train, held_out=args.held_out, frames=args.frames,
                              idm=dataclasses.replace(d.idm, epochs=args.idm_epochs, seed=args.seed),
                              adapter_epochs=args.adapter_epochs, val_fraction=args.val_fraction, seed=args.seed,
                              labels=args.labels, hold=args.hold, towers=not args.no_towers,
                              tower_epochs=args.tower_epochs)

    def go() -> int:
        result = recipe.run(args.out, cfg, log=lambda s: print(s, file=sys.stderr))
        print(recipe.format_table(result))
        print(json.dumps(result["seconds"]))
        return 0

    return run(go)


if __name__ == "__main__":
    raise SystemExit(main())
