"""Command line of the converter: released PyTorch checkpoints -> a jaxadapter backbone folder.

    python -m jaxadapter.convert vpt --model foundation-model-1x.model --weights foundation-model-1x.weights --out weights/vpt-1x
    python -m jaxadapter.convert siglip2 --checkpoint DIR --out weights/siglip2-b16

(``python convert_weights.py`` is the same.) The readers and key tables live in
:mod:`jaxadapter.backbones`; nothing in a checkpoint is ever executed. For SigLIP the folder's
``preprocessor_config.json`` (its Hugging Face image processor) is recorded in the output's ``config.json``;
the summary line says whether it came from that file or, without one, from the transformers class defaults.
"""

from __future__ import annotations

import argparse

from .backbones import siglip, vpt
from .backbones.checkpoints import save_converted, summary_line
from .cli import run


def convert(args: argparse.Namespace) -> int:
    if args.family == "vpt":
        config, params, summary = vpt.convert_checkpoint(args.model, args.weights)
        kind = "vpt"
        source = {"model": str(args.model), "weights": str(args.weights)}
    else:
        kind, config, params, summary = siglip.convert_checkpoint(args.checkpoint)
        source = {"checkpoint": str(args.checkpoint)}
    save_converted(args.out, kind, config, params, source=source)
    # SigLIP: the image preprocessing recorded, and whether it is the folder's own or the class defaults
    pre = f"; {summary['preprocessing']}" if "preprocessing" in summary else ""
    print(f"{kind}: {summary_line(summary)}{pre} -> {args.out}")
    return 0


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="convert_weights.py",
        description="Convert released PyTorch checkpoints into jaxadapter backbone folders "
        "(params.safetensors + config.json). Nothing in a checkpoint is ever executed.",
    )
    sub = p.add_subparsers(dest="family", required=True)
    p_vpt = sub.add_parser("vpt", help="OpenAI VPT: a .model file (kwargs) and its .weights (state dict)")
    p_vpt.add_argument("--model", required=True, help="e.g. foundation-model-1x.model")
    p_vpt.add_argument("--weights", required=True, help="e.g. foundation-model-1x.weights")
    p_vpt.add_argument("--out", required=True, help="output folder, e.g. weights/vpt-1x")
    for name in ("siglip2", "siglip"):
        p_sig = sub.add_parser(name, help="a local Hugging Face SigLIP/SigLIP2 folder (save_pretrained layout)")
        p_sig.add_argument(
            "--checkpoint", required=True, help="folder with config.json and model.safetensors / shards / pytorch_model.bin"
        )
        p_sig.add_argument("--out", required=True, help="output folder, e.g. weights/siglip2-b16")
    return p


def main(argv=None) -> int:
    """``convert_weights.py vpt --model M --weights W --out DIR`` | ``convert_weights.py siglip2 --checkpoint DIR --out DIR``."""
    args = parser().parse_args(argv)
    return run(lambda: convert(args), resume_hint="nothing was written; run it again")


if __name__ == "__main__":
    raise SystemExit(main())
