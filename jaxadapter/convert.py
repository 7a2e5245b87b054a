"""Command line of the converter: released PyTorch checkpoints -> a jaxadapter backbone folder.

    python -m jaxadapter.convert vpt --model foundation-model-1x.model --weights foundation-model-1x.weights --out weights/vpt-1x
    python -m jaxadapter.convert siglip2 --checkpoint DIR --out weights/siglip2-b16
    python -m jaxadapter.convert idm --model 4x_idm.model --weights 4x_idm.weights --out weights/idm-4x

(``python convert_weights.py`` is the same.) The readers and key tables live in
:mod:`jaxadapter.backbones`; nothing in a checkpoint is ever executed. For SigLIP the folder's
``preprocessor_config.json`` (its Hugging Face image processor) is recorded in the output's ``config.json``;
the summary line says whether it came from that file or, without one, from the transformers class defaults.
A full SigLIP model's folder (``Siglip(2)Model``) gives both towers, the text tower with the model's
``logit_scale`` and ``logit_bias`` (:attr:`jaxadapter.backbones.siglip.SiglipBackbone.text`); a vision-only one
gives the vision tower.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .args import describe
from .cli import run, start

SIGLIP_FAMILIES = {
    "siglip2": "Google SigLIP2: a local Hugging Face folder of Siglip2Model / Siglip2VisionModel (NaFlex) or a "
               "fixed-resolution SigLIP2 saved as SiglipModel / SiglipVisionModel (save_pretrained layout)",
    "siglip": "Google SigLIP 1: a local Hugging Face folder of SiglipModel / SiglipVisionModel (save_pretrained "
              "layout); the same reader as siglip2, which tells the two apart by the folder's config.json",
}


def parser(prog: str | None = None) -> argparse.ArgumentParser:
    """``prog``: the name the command was called by (``convert_weights.py`` or ``python -m jaxadapter.convert``)."""
    p = argparse.ArgumentParser(prog=prog or _prog(), description=describe(__doc__) + " Nothing in a checkpoint is ever executed.")
    sub = p.add_subparsers(dest="family", required=True)
    p_vpt = sub.add_parser("vpt", help="OpenAI VPT: a .model file (kwargs) and its .weights (state dict)",
                           description="Convert an OpenAI VPT checkpoint: a .model file (its kwargs) and its .weights")
    p_vpt.add_argument("--model", type=Path, required=True, help="e.g. foundation-model-1x.model")
    p_vpt.add_argument("--weights", type=Path, required=True, help="e.g. foundation-model-1x.weights")
    p_vpt.add_argument("--out", type=Path, required=True, help="output folder, e.g. weights/vpt-1x")
    p_idm = sub.add_parser("idm", help="OpenAI VPT's inverse dynamics model: 4x_idm.model and 4x_idm.weights",
                           description="Convert OpenAI VPT's inverse dynamics model: 4x_idm.model and 4x_idm.weights")
    p_idm.add_argument("--model", type=Path, required=True, help="e.g. 4x_idm.model")
    p_idm.add_argument("--weights", type=Path, required=True, help="e.g. 4x_idm.weights")
    p_idm.add_argument("--out", type=Path, required=True, help="output folder, e.g. weights/idm-4x")
    for name, text in SIGLIP_FAMILIES.items():
        p_sig = sub.add_parser(name, help=text, description=f"Convert {text}. A full model's folder (Siglip(2)Model) "
                                                            "converts the text tower too, with logit_scale and logit_bias.")
        p_sig.add_argument("--checkpoint", type=Path, required=True,
                           help="folder with config.json and model.safetensors / shards / pytorch_model.bin")
        p_sig.add_argument("--out", type=Path, required=True, help=f"output folder, e.g. weights/{name}-b16")
    return p


def _prog() -> str:
    script = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else ""
    return script if script.endswith(".py") and script != "convert.py" else "python -m jaxadapter.convert"


start(__name__, lambda: parser().parse_args())  # --help and bad flags answer here, before jax and torch are imported

from .backbones import idm, siglip, vpt  # noqa: E402
from .backbones.checkpoints import save_converted, summary_line  # noqa: E402


def convert(args: argparse.Namespace) -> int:
    if args.family in ("vpt", "idm"):
        config, params, summary = (vpt if args.family == "vpt" else idm).convert_checkpoint(args.model, args.weights)
        kind = args.family
        source = {"model": str(args.model), "weights": str(args.weights)}
    else:
        kind, config, params, summary = siglip.convert_checkpoint(args.checkpoint)
        source = {"checkpoint": str(args.checkpoint)}
    save_converted(args.out, kind, config, params, source=source)
    # SigLIP: the image preprocessing recorded, and whether it is the folder's own or the class defaults
    pre = f"; {summary['preprocessing']}" if "preprocessing" in summary else ""
    text = f"; {summary['text']}" if "text" in summary else ""  # SigLIP from a full model: the text tower
    print(f"{kind}: {summary_line(summary)}{pre}{text} -> {args.out}")
    return 0


def main(argv=None) -> int:
    """``convert_weights.py vpt --model M --weights W --out DIR`` | ``convert_weights.py siglip2 --checkpoint DIR --out DIR``."""
    args = parser().parse_args(argv)  # convert_weights.py calls this
    return run(lambda: convert(args), resume_hint="nothing was written; run it again")


if __name__ == "__main__":
    raise SystemExit(main())
