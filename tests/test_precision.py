"""bfloat16 compute against the float32 reference: backbones at their real widths, the adapter step, the cache.

fp32 is the parity reference (tests/test_vpt.py, tests/test_siglip.py). Here ``precision="bf16"`` (bfloat16
weights and operands, float32 accumulation, float32 norms / softmax / residuals / heads) is measured against
fp32 on the same random weights and frames. The bounds are the quality the bf16 setting promises; the
measured values (and so the margins) are stated next to each.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxadapter.nn as nn
from jaxadapter.backbones import load_backbone, siglip, vpt
from jaxadapter.backbones.checkpoints import save_converted
from jaxadapter.data import features, synthetic
from jaxadapter.data.extract import extract
from jaxadapter.errors import AdapterError, CacheError
from jaxadapter.training import adapters, losses
from tests.reference import vpt_torch as R


def _cosine_rows(a, b) -> np.ndarray:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return (a * b).sum(-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))


def _frames(n, h, w, seed=0) -> np.ndarray:
    """Frames with structure (smooth gradients, blocks) and noise, not pure noise: closer to game frames."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    out = np.empty((n, h, w, 3), np.uint8)
    for i in range(n):
        base = 128 + 100 * np.sin(2 * np.pi * (rng.uniform(0.5, 3) * xx + rng.uniform(0.5, 3) * yy + i / n))
        blocks = rng.integers(-60, 60, (h // 8 + 1, w // 8 + 1, 3)).repeat(8, 0).repeat(8, 1)[:h, :w]
        out[i] = np.clip(base[..., None] + blocks + rng.integers(-20, 20, (h, w, 3)), 0, 255)
    return out


# ------------------------------------------------------------------------------------ nn precision rule


def test_products_take_bf16_operands_and_accumulate_in_fp32(rng):
    a = jnp.asarray(rng.standard_normal((64, 256)), jnp.float32)
    w = jnp.asarray(rng.standard_normal((256, 32)), jnp.float32)
    exact = np.asarray(a, np.float64) @ np.asarray(w, np.float64)
    y32 = nn.dense({"weight": w}, a)
    y16 = nn.dense({"weight": w.astype(jnp.bfloat16)}, a)  # the weight's dtype decides
    assert y32.dtype == y16.dtype == jnp.float32
    assert np.array_equal(np.asarray(y32), np.asarray(jnp.matmul(a, w)))  # fp32: exactly the plain product
    # bf16 operands (8 bits of mantissa) but a float32 sum: the error is the rounding of the inputs only
    # (~2^-9 relative per operand, averaging out over 256 terms), far from a bf16 accumulation's 256 x 2^-9.
    err = np.abs(np.asarray(y16) - exact).max() / np.abs(exact).max()
    assert 1e-4 < err < 1e-2, err
    ab = np.asarray(a.astype(jnp.bfloat16), np.float64) @ np.asarray(w.astype(jnp.bfloat16), np.float64)
    assert np.abs(np.asarray(y16) - ab).max() / np.abs(ab).max() < 1e-5  # = rounded inputs, float32 sums


# -------------------------------------------------------------------------------------------- SigLIP2


def test_siglip2_b16_bf16_pooled_embedding_cosine():
    # SigLIP2-B/16-224 at its real width (768, 12 heads, MLP 3072); 2 of its 12 layers keep the test fast.
    cfg = siglip.SiglipVisionConfig(num_hidden_layers=2)
    params = siglip.init(jax.random.PRNGKey(0), cfg)
    fp32 = siglip.SiglipBackbone("siglip", cfg, params, precision="fp32")
    bf16 = siglip.SiglipBackbone("siglip", cfg, params, precision="bf16")
    assert bf16.identity == fp32.identity
    qkv = bf16.prepared["encoder"]["stacked"]["self_attn"]["qkv"]
    assert qkv["weight"].dtype == jnp.bfloat16 and qkv["bias"].dtype == jnp.float32
    assert bf16.prepared["encoder"]["stacked"]["layer_norm1"]["weight"].dtype == jnp.float32
    assert bf16.prepared["embeddings"]["position_embedding"]["weight"].dtype == jnp.float32
    frames = _frames(4, 224, 224)
    a, b = fp32.encode(frames), bf16.encode(frames)
    assert b.dtype == np.float32 and b.shape == (4, 768)
    cos = _cosine_rows(a, b)
    print(f"\nsiglip2 bf16 cosine min {cos.min():.6f}")
    # measured: min 0.99998 (2 layers, 4 frames); the promise for the pooled embedding is >= 0.999.
    assert cos.min() >= 0.999, cos


# ----------------------------------------------------------------------------------------------- VPT


def _vpt_1x_config(layers=2, size=32) -> vpt.VPTConfig:
    """VPT-1x's widths (CNN 64/128/128, hidsize 1024, 16 heads, memory 256): 2 of its 4 blocks and 32x32
    frames (1/16 of the CNN's work; the conv widths are the real ones) to stay fast."""
    kwargs = dict(R.KWARGS_1X, n_recurrence_layers=layers, img_shape=[size, size, 3])
    return vpt.VPTConfig.from_model_dict({"model": {"args": {"net": {"args": kwargs}, "pi_head_opts": R.PI_HEAD_1X}}})


@pytest.fixture(scope="module")
def vpt_1x_pair():
    cfg = _vpt_1x_config()
    params = vpt.init(jax.random.key(0), cfg)
    fp32 = vpt.VPTBackbone(cfg, params, chunk=32, precision="fp32")
    bf16 = vpt.VPTBackbone(cfg, params, chunk=32, precision="bf16")
    frames = _frames(64, 32, 32, seed=1)  # two chunks: the transformer state is carried in both precisions
    return fp32, bf16, frames


def test_vpt_1x_bf16_weights_where_they_should_be(vpt_1x_pair):
    fp32, bf16, _ = vpt_1x_pair
    assert bf16.identity == fp32.identity and bf16.precision == "bf16"
    net = bf16.params["net"]
    assert net["img_process"]["cnn"]["stacks"][1]["firstconv"]["layer"]["weight"].dtype == jnp.bfloat16
    assert net["img_process"]["cnn"]["stacks"][1]["firstconv"]["norm"]["weight"].dtype == jnp.float32
    assert net["recurrent_layer"]["blocks"][0]["r"]["orc_block"]["q_layer"]["weight"].dtype == jnp.bfloat16
    assert net["recurrent_layer"]["blocks"][0]["r"]["orc_block"]["b_nd"].dtype == jnp.float32
    assert net["final_ln"]["weight"].dtype == jnp.float32
    assert bf16.params["pi_head"]["buttons"]["linear_layer"]["weight"].dtype == jnp.float32  # heads in fp32


def test_vpt_1x_bf16_latent_and_zero_shot_head(vpt_1x_pair):
    fp32, bf16, frames = vpt_1x_pair
    a, b = fp32.encode(frames), bf16.encode(frames)
    assert b.dtype == np.float32 and b.shape == (64, 1024)
    cos = _cosine_rows(a, b)
    print(f"\nvpt bf16 cosine min {cos.min():.6f} mean {cos.mean():.6f}")
    # measured: min 0.99949, mean 0.99968 (2 blocks, 64 frames in two 32-frame chunks); the bound leaves a margin
    # of 0.001.
    assert cos.min() >= 0.9985, (cos.min(), cos.mean())
    lp32, lp16 = fp32.action_log_probs(frames), bf16.action_log_probs(frames)
    for head, min_agree in (("buttons", 0.85), ("camera", 0.95)):
        p32 = np.exp(lp32[head])
        assert np.allclose(np.exp(lp16[head]).sum(-1), 1.0, atol=1e-4)  # a float32 log-softmax
        kl = (p32 * (lp32[head] - lp16[head])).sum(-1)
        # What the zero-shot baseline uses (log-probs of the true classes, marginals) moves by little: measured
        # KL(fp32 || bf16) per frame mean 2.7e-5 nats (both heads), max 4.6e-5 (64 frames); bound 10x+ that.
        assert kl.mean() < 5e-4 and kl.max() < 1e-3, (head, kl.mean(), kl.max())
        # The argmax of a *random* head is a near-tie: its 8641 (121) logits are i.i.d.-like, the median fp32
        # top-1 vs top-2 margin is 0.05 (0.07) nats, as large as bf16's largest log-prob change (0.05). The
        # issue's ">= 99% agreement" needs a trained head's margins; measured here (64 frames): 0.97 buttons, 0.97
        # camera (0.89 and 0.98 over 128 frames).
        agree = np.mean(lp32[head].argmax(-1) == lp16[head].argmax(-1))
        print(f"{head}: KL mean {kl.mean():.2e} max {kl.max():.2e}, argmax agreement {agree:.3f}")
        assert agree >= min_agree, (head, agree)


# ------------------------------------------------------------------------------------------ adapters


def _adapter_batch(cfg, b=32, seed=0):
    rng = np.random.default_rng(seed)
    feats = jnp.asarray(rng.standard_normal((b, cfg.window, cfg.feature_dim)), jnp.float32)
    prev = jnp.asarray(rng.random((b, cfg.window - 1, cfg.action_dim)) < 0.3, jnp.float32)
    return feats, prev, rng.integers(0, cfg.n_button_classes, b), rng.integers(0, cfg.n_camera_classes, b)


@pytest.mark.parametrize("kind", ["transformer", "film"])
def test_adapter_mixed_precision_loss_and_gradients(kind):
    # The transformer at its default width with one block: the query-only last block, which every step runs and
    # which holds every product of a block; a second, full block takes its two compiles from 3.4 to 8.6 s (-n 0)
    # and moves the measured numbers below by little (loss 1.4e-5, gradient cosine 0.99999 with it)
    widths = {"depth": 1} if kind == "transformer" else {}
    cfg32 = adapters.make_config(kind, 1024, 8, **widths)
    cfg16 = adapters.make_config(kind, 1024, 8, precision="bf16", **widths)
    params = adapters.init(jax.random.PRNGKey(1), cfg32)
    # open the gates / FiLM generator so that every path carries signal into the comparison
    params = jax.tree_util.tree_map(lambda x: x + 0.05 if x.ndim <= 1 and x.size == 1 else x, params)
    if kind == "film":
        params["film"]["weight"] = 0.05 * jax.random.normal(jax.random.PRNGKey(2), params["film"]["weight"].shape)
    feats, prev, button, camera = _adapter_batch(cfg32)

    def loss(p, cfg):
        bl, cl = adapters.apply(p, cfg, feats, prev)
        return losses.training_loss(bl, cl, button, camera), (bl, cl)

    (l32, (bl32, _)), g32 = jax.jit(jax.value_and_grad(loss, has_aux=True), static_argnums=1)(params, cfg32)
    (l16, (bl16, _)), g16 = jax.jit(jax.value_and_grad(loss, has_aux=True), static_argnums=1)(params, cfg16)
    assert bl16.dtype == jnp.float32 and l16.dtype == jnp.float32
    leaves32, leaves16 = jax.tree_util.tree_leaves(g32), jax.tree_util.tree_leaves(g16)
    assert all(g.dtype == jnp.float32 for g in leaves16)  # float32 master weights get float32 gradients
    assert abs(float(l16) - float(l32)) / float(l32) < 1e-3  # measured 2.0e-5 (transformer), 1.7e-5 (film)
    flat32 = np.concatenate([np.ravel(g) for g in leaves32])
    flat16 = np.concatenate([np.ravel(g) for g in leaves16])
    assert _cosine_rows(flat32, flat16) > 0.999  # measured 0.99999 (both)


def test_adapter_precision_is_validated():
    with pytest.raises(AdapterError, match="precision"):
        adapters.make_config("transformer", 16, 4, precision="fp16")
    cfg = adapters.make_config("film", 16, 4, precision="bf16")
    assert adapters.config_from_dict(adapters.config_to_dict(cfg)) == cfg


# -------------------------------------------------------------------------------------- cache manifest


def test_cache_records_precision_and_refuses_another(tmp_path):
    cfg = siglip.SiglipVisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                                    image_size=32, patch_size=16)
    save_converted(tmp_path / "bb", "siglip", siglip.config_to_dict(cfg), siglip.init(jax.random.PRNGKey(0), cfg),
                   source={"random_init": True})
    synthetic.write_dataset(tmp_path / "data", 1, 24, 0, progress=False)
    with pytest.raises(ValueError, match="fp32, bf16"):
        load_backbone(tmp_path / "bb", precision="fp16")
    quiet = dict(progress=False, log=lambda *a: None)
    extract(tmp_path / "bb", tmp_path / "data", tmp_path / "cache", precision="bf16", **quiet)
    manifest = json.loads((tmp_path / "cache" / "manifest.json").read_text())
    assert manifest["precision"] == "bf16"
    with pytest.raises(CacheError, match="computed by the backbone in bf16, not fp32"):
        extract(tmp_path / "bb", tmp_path / "data", tmp_path / "cache", precision="fp32", **quiet)
    again = extract(load_backbone(tmp_path / "bb", precision="bf16"), tmp_path / "data", tmp_path / "cache", **quiet)
    assert again["skipped"] == 1  # the same precision resumes
    opened = features.open_cache(tmp_path / "cache", expect={"precision": "bf16"})
    assert opened is not None
