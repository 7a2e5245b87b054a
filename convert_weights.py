#!/usr/bin/env python
"""Convert released VPT (policies and the IDM) / SigLIP2 PyTorch checkpoints into jaxadapter backbone folders.

    python convert_weights.py vpt --model foundation-model-1x.model --weights foundation-model-1x.weights --out weights/vpt-1x
    python convert_weights.py siglip2 --checkpoint DIR --out weights/siglip2-b16
    python convert_weights.py idm --model 4x_idm.model --weights 4x_idm.weights --out weights/idm-4x

Same as ``python -m jaxadapter.convert``.
"""

from jaxadapter.convert import main

if __name__ == "__main__":
    raise SystemExit(main())
