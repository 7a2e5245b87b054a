#!/usr/bin/env python
"""Convert released VPT (policies and the IDM) / SigLIP2 PyTorch checkpoints into jaxadapter backbone folders.

    python convert_weights.py vpt --model foundation-model-1x.model --weights foundation-model-1x.weights --out weights/vpt-1x
    python convert_weights.py siglip2 --checkpoint DIR --out weights/siglip2-b16
    python convert_weights.py idm --model 4x_idm.model --weights 4x_idm.weights --out weights/idm-4x

Same as ``python -m jaxadapter.convert``.
"""

import runpy

if __name__ == "__main__":
    # run as that module runs, so that --help and a bad flag answer before jax and torch are imported
    runpy.run_module("jaxadapter.convert", run_name="__main__")
