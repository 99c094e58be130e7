"""The stage-2 monitor (rmjax.models.monitor, rmjax.models.prompt) on a tiny random Qwen3-VL.

One model with the frozen stage-1 branch (H=4 steps, delta=2, 2 cameras, 32 px) is built and
compiled once per module; every test reuses its jitted forward / gradient. Tolerances:
exact equality where the computation is the same (zero-init identity, masked labels), 1e-6
where only masked-out inputs change (causality, padding).
"""

import dataclasses
import re

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs.pretrain import TINY_QWEN3_VL, VISION_LORA_TARGETS
from configs.monitor import LORA_TARGETS, TRAINABLE, TRAINABLE_WITH_BRANCH
from rmjax.data.distinct import BRANCH_FRAME_KEYS, DISTINCT_FRAME_KEYS, WINDOW_FRAME_KEYS, distinct_inputs
from rmjax.lora import LoRAConfig, init_lora, merge_lora
from rmjax.losses.monitor import MonitorLossWeights
from rmjax.models import monitor, prompt
from rmjax.models.pretrain import PretrainConfig, build_pretrain_model, export_pretrained_branch, \
    load_pretrained_branch
from rmjax.models.qwen3_vl.config import Qwen3VLConfig
from rmjax.models.qwen3_vl.text import attention_mask_4d
from rmjax.train.optim import trainable_mask
from rmjax.train.step import value_and_trainable_grad
from tiny_tokenizer import save_tiny_tokenizer

H, DELTA, C, SIZE, P = 4, 2, 2, 32, 16
PAD_ROW, NUM_PADDED = 1, 2  # row 1 of the batch starts 2 steps before its episode


def _qwen_config(lora_targets=LORA_TARGETS):
    return Qwen3VLConfig.from_hf_dict(TINY_QWEN3_VL, lora=LoRAConfig(4, 8.0, tuple(lora_targets)))


def _host_batch(seed=0):
    rng = np.random.default_rng(seed)
    pad_mask = np.ones((2, H), bool)
    pad_mask[PAD_ROW, :NUM_PADDED] = False
    label_mask = pad_mask.copy()
    label_mask[0, 1] = False  # one unlabelled but valid step
    return {
        "frames": rng.integers(0, 256, (2, H + DELTA, C, SIZE, SIZE, 3)).astype(np.uint8),
        "instruction": np.array([b"pick", b"push it"]),
        "pad_mask": pad_mask,
        "label_mask": label_mask,
        "phase": rng.integers(0, 7, (2, H)).astype(np.int32),
        "failure": rng.integers(0, 2, (2, H)).astype(np.int32),
        "completion": rng.integers(0, 2, (2, H)).astype(np.int32),
        "valid": np.ones((2,), bool),
    }


class Setup:
    def __init__(self):
        self.qwen = _qwen_config()
        tokenizer = prompt.make_tokenizer(self.qwen, "byte")
        self.layout = prompt.layout_for(self.qwen, tokenizer, num_steps=H, num_cameras=C, image_size=(SIZE, SIZE),
                                        max_instruction_tokens=P)
        self.encoder = prompt.PromptEncoder(self.layout, tokenizer, self.qwen)
        self.pretrain_config = PretrainConfig(num_cameras=C, state_dim=8, action_dim=4, tau_max=4, width=32,
                                              num_heads=2, mlp_dim=64, context_layers=1)
        config = monitor.MonitorConfig(num_cameras=C, window=H, context_delta=DELTA, fusion_heads=2)
        self.model = monitor.MonitorModel(config, self.qwen, self.layout, self.qwen.vision, self.pretrain_config)
        self.host = _host_batch()
        self.batch = self.encoder.device_batch(self.host)
        self.params = jax.jit(lambda rng: nn.meta.unbox(monitor.init_monitor_params(self.model, rng, self.batch)))(
            jax.random.PRNGKey(0))
        self.forward = jax.jit(lambda params, batch: self.model.apply({"params": params},
                                                                       *monitor.model_inputs(batch)))
        self.weights = MonitorLossWeights()

        def loss(params, batch, rng):
            return monitor.monitor_loss(params, batch, self.model, self.weights)

        self.loss = loss
        self.mask = trainable_mask(self.params, TRAINABLE + TRAINABLE_WITH_BRANCH)
        self.grad = jax.jit(lambda params, batch: value_and_trainable_grad(loss, params, self.mask, batch, None))
        self.plain_grad = jax.jit(jax.grad(lambda params, batch: loss(params, batch, None)[0]))

    def outputs(self, batch=None, params=None):
        return jax.tree.map(np.asarray, self.forward(self.params if params is None else params,
                                                     self.batch if batch is None else batch))


@pytest.fixture(scope="module")
def setup():
    return Setup()


def _flat(tree):
    return {monitor.sharding.path_str(path): leaf for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]}


# -- prompt layout (host side) ----------------------------------------------------------------


def test_layout_ids_and_byte_tokenizer(setup):
    layout, batch = setup.layout, setup.batch
    tokenizer = setup.encoder.tokenizer
    qwen_special = {setup.qwen.image_token_id, setup.qwen.video_token_id, setup.qwen.vision_start_token_id,
                    setup.qwen.vision_end_token_id}
    assert tokenizer.readout_token_id not in qwen_special and tokenizer.im_start_id not in qwen_special
    text_ids = tokenizer.encode(prompt.user_turn("pick \xe9"))
    assert text_ids[0] == tokenizer.im_start_id and len(text_ids) == 1 + len("user\npick \xe9\n".encode())
    assert max(text_ids[1:]) < tokenizer.byte_range
    ids = batch["input_ids"]
    assert ids.shape == (2, layout.length) and layout.length == P + H * (C * (4 + 2) + 1)
    readouts = np.asarray(layout.readout_positions)
    assert np.all(ids[:, readouts] == layout.readout_token_id)
    assert np.sum(ids == layout.readout_token_id) == 2 * H
    assert np.sum(ids[0] == setup.qwen.image_token_id) == H * C * layout.tokens_per_image
    # Left-padded instruction: "<|im_start|>user\npick\n" = 11 tokens at the end of the block.
    assert batch["attention_mask"][0, :P].tolist() == [0] * (P - 11) + [1] * 11
    assert batch["position_ids"].shape == (2, 3, layout.length)


def test_hf_tokenizer_gets_the_next_free_id_for_the_readout(setup, tmp_path):
    hf = save_tiny_tokenizer(tmp_path, words=("[PAD]", "[UNK]", "user", "pick", "up"))
    tokenizer = prompt.make_tokenizer(setup.qwen, "hf", str(tmp_path))
    assert tokenizer.readout_token_id == len(hf) == 6 and tokenizer.pad_token_id == 0
    assert tokenizer.encode(prompt.user_turn("pick up")) == [5, 2, 3, 4]
    with pytest.raises(ValueError, match="outside the model's embedding table"):
        prompt.HFTokenizer(hf, setup.qwen.replace(text=dataclasses.replace(setup.qwen.text, vocab_size=6)))
    # The kind is explicit: neither kind stands in for the other.
    with pytest.raises(ValueError, match="needs tokenizer_dir"):
        prompt.make_tokenizer(setup.qwen, "hf", "")
    with pytest.raises(ValueError, match="reads no files"):
        prompt.make_tokenizer(setup.qwen, "byte", str(tmp_path))
    with pytest.raises(ValueError, match="unknown tokenizer kind 'bpe'"):
        prompt.make_tokenizer(setup.qwen, "bpe", str(tmp_path))


def test_long_instruction_is_truncated_with_a_warning(setup, caplog):
    ids, count = setup.encoder.instruction_ids("a much longer instruction than sixteen tokens")
    assert count == P and ids[0] == setup.encoder.tokenizer.im_start_id
    assert "truncated" in caplog.text


def test_padded_window_gets_the_positions_of_the_shorter_window(setup):
    """Valid tokens of a window padded by 2 steps = the unpadded 2-step window, ids and MRoPE positions."""
    batch = setup.batch
    short_layout = prompt.layout_for(setup.qwen, setup.encoder.tokenizer, num_steps=H - NUM_PADDED, num_cameras=C,
                                     image_size=(SIZE, SIZE), max_instruction_tokens=P)
    short = prompt.PromptEncoder(short_layout, setup.encoder.tokenizer, setup.qwen).encode(
        setup.host["instruction"][PAD_ROW:PAD_ROW + 1], np.ones((1, H - NUM_PADDED), bool))
    valid = batch["attention_mask"][PAD_ROW].astype(bool)
    short_valid = short["attention_mask"][0].astype(bool)
    np.testing.assert_array_equal(batch["input_ids"][PAD_ROW][valid], short["input_ids"][0][short_valid])
    np.testing.assert_array_equal(batch["position_ids"][PAD_ROW][:, valid], short["position_ids"][0][:, short_valid])
    # Every token of the padded steps is masked.
    start = P
    assert not batch["attention_mask"][PAD_ROW, start:start + NUM_PADDED * setup.layout.step_length].any()


def test_readout_attention_mask(setup):
    """Octo #75: no earlier token attends to a readout; a padded step's readout is attended by nobody."""
    layout, batch = setup.layout, setup.batch
    mask = np.asarray(attention_mask_4d(jnp.asarray(batch["attention_mask"]), 2, layout.length))[:, 0]
    for row in range(2):
        for step, position in enumerate(layout.readout_positions):
            assert not mask[row, :position, position].any(), (row, step)
            if batch["pad_mask"][row, step]:
                assert mask[row, position, position]
                first_image = position - layout.step_length + 1
                assert mask[row, position, first_image:position + 1].all()  # its own timestep's images
            else:
                assert not mask[row, :, position].any()
        # no valid token attends to a padded step
        padded_tokens = np.repeat(~batch["pad_mask"][row], layout.step_length)
        assert not mask[row][:, P:][:, padded_tokens][batch["attention_mask"][row].astype(bool)].any()


# -- the model -----------------------------------------------------------------------------------


def test_zero_init_fusion_is_the_identity(setup):
    out = setup.outputs()
    assert out["readout"].shape == (2, H, setup.qwen.text.hidden_size)
    assert out["phase_logits"].shape == (2, H, 7) and out["fail_logits"].shape == (2, H)
    np.testing.assert_array_equal(out["fused_prog"], out["readout"])
    np.testing.assert_array_equal(out["fused_fail"], out["readout"])
    head = setup.params["phase_head"]
    np.testing.assert_allclose(out["phase_logits"], out["readout"] @ head["kernel"] + head["bias"], atol=1e-5)
    # The test can fail: with non-zero output projections the fused features differ.
    params = jax.tree.map(lambda x: x, setup.params)
    params["fusion_fail"] = dict(params["fusion_fail"])
    params["fusion_fail"]["adapter_out"] = {"kernel": jnp.ones_like(params["fusion_fail"]["adapter_out"]["kernel"]),
                                            "bias": params["fusion_fail"]["adapter_out"]["bias"]}
    changed = setup.outputs(params=params)
    assert np.abs(changed["fused_fail"] - changed["readout"]).max() > 1e-3
    np.testing.assert_array_equal(changed["fused_prog"], changed["readout"])


@pytest.mark.parametrize("frame_index", [DELTA + 2, 1])
def test_causality(setup, frame_index):
    """Changing frame k never changes an earlier readout. Window frame D + k is step k's image
    (and the pair start of step k + D); frame i < D only enters the branch pair of step i."""
    base = setup.outputs()
    batch = dict(setup.batch)
    frames = batch["frames"].copy()
    frames[:, frame_index] = 255 - frames[:, frame_index]
    batch["frames"] = frames
    changed = setup.outputs(batch)
    step = frame_index - DELTA if frame_index >= DELTA else frame_index
    for key in ("readout", "fused_prog", "fused_fail", "phase_logits", "fail_logits", "comp_logits"):
        np.testing.assert_allclose(changed[key][:, :step], base[key][:, :step], atol=1e-6, err_msg=key)
    fused_change = np.abs(changed["phase_logits"][0, step] - base["phase_logits"][0, step]).max()
    readout_change = np.abs(changed["readout"][0, step] - base["readout"][0, step]).max()
    if frame_index >= DELTA:
        assert readout_change > 1e-4
    else:  # branch-only frame: the VLM readouts do not move, the fused prediction does
        np.testing.assert_allclose(changed["readout"], base["readout"], atol=1e-6)
        params = jax.tree.map(lambda x: x, setup.params)
        params["fusion_prog"] = dict(params["fusion_prog"])
        params["fusion_prog"]["adapter_out"] = {
            "kernel": jnp.full_like(params["fusion_prog"]["adapter_out"]["kernel"], 0.1),
            "bias": params["fusion_prog"]["adapter_out"]["bias"]}
        fused_change = np.abs(setup.outputs(batch, params)["phase_logits"][0, step]
                              - setup.outputs(None, params)["phase_logits"][0, step]).max()
    assert max(fused_change, readout_change) > 1e-4


def test_padded_frames_do_not_reach_valid_readouts(setup):
    base = setup.outputs()
    batch = dict(setup.batch)
    frames = batch["frames"].copy()
    frames[PAD_ROW, DELTA:DELTA + NUM_PADDED] = 0
    batch["frames"] = frames
    changed = setup.outputs(batch)
    np.testing.assert_allclose(changed["readout"][PAD_ROW, NUM_PADDED:], base["readout"][PAD_ROW, NUM_PADDED:],
                               atol=1e-6)


def test_padded_window_equals_the_shorter_unpadded_window(setup):
    """Row 1 (2 padded steps) at its valid steps == a 2-step window of the same frames, through
    the whole model (VLM readouts, branch pairs, fusion, heads); the params do not depend on H."""
    short_steps = H - NUM_PADDED
    layout = prompt.layout_for(setup.qwen, setup.encoder.tokenizer, num_steps=short_steps, num_cameras=C,
                               image_size=(SIZE, SIZE), max_instruction_tokens=P)
    config = dataclasses.replace(setup.model.config, window=short_steps)
    model = monitor.MonitorModel(config, setup.qwen, layout, setup.qwen.vision, setup.pretrain_config)
    host = {"frames": setup.host["frames"][PAD_ROW:PAD_ROW + 1, NUM_PADDED:],
            "instruction": setup.host["instruction"][PAD_ROW:PAD_ROW + 1], "pad_mask": np.ones((1, short_steps), bool)}
    batch = prompt.PromptEncoder(layout, setup.encoder.tokenizer, setup.qwen).device_batch(host)
    params = dict(setup.params)  # non-zero fusion outputs, so the branch matters too
    for target in ("fusion_prog", "fusion_fail"):
        params[target] = {name: {"kernel": jnp.full_like(module["kernel"], 0.05), "bias": module["bias"]}
                          if name in ("adapter_out", "attention_out") else module
                          for name, module in setup.params[target].items()}
    short = jax.jit(lambda params, b: model.apply({"params": params}, *monitor.model_inputs(b)))(params, batch)
    padded = setup.outputs(params=params)
    assert np.abs(padded["fused_fail"] - padded["readout"]).max() > 1e-3
    for key in ("readout", "fused_prog", "fused_fail", "phase_logits", "fail_logits", "comp_logits"):
        np.testing.assert_allclose(padded[key][PAD_ROW, NUM_PADDED:], np.asarray(short[key])[0], atol=1e-5,
                                   err_msg=key)


def test_unlabelled_positions_change_neither_loss_nor_gradients(setup):
    (loss, _), grads = setup.grad(setup.params, setup.batch)
    batch = dict(setup.batch)
    unsupervised = ~(batch["label_mask"] & batch["pad_mask"])
    assert unsupervised.any()
    for key, high in (("phase", 7), ("failure", 2), ("completion", 2)):
        batch[key] = np.where(unsupervised, (batch[key] + 1) % high, batch[key]).astype(np.int32)
    (loss_changed, _), grads_changed = setup.grad(setup.params, batch)
    assert float(loss) == float(loss_changed)
    jax.tree.map(np.testing.assert_array_equal, grads, grads_changed)
    batch["phase"] = np.where(unsupervised, batch["phase"], (batch["phase"] + 1) % 7).astype(np.int32)
    (loss_labelled, _), _ = setup.grad(setup.params, batch)
    assert float(loss_labelled) != float(loss)


def test_trainable_set_and_zero_gradients_for_frozen_params(setup):
    mask = _flat(setup.mask)
    expected = re.compile(r"vlm/.*/lora_(a|b)|readout_embedding|(phase|comp|fail)_head/.*|fusion_(prog|fail)/.*")
    assert {path for path, trains in mask.items() if trains} == {path for path in mask if expected.fullmatch(path)}
    assert any(re.fullmatch(r"vlm/visual/.*lora_b", p) for p in mask) and \
        any(re.fullmatch(r"vlm/language_model/.*lora_b", p) for p in mask)

    _, grads = setup.grad(setup.params, setup.batch)
    grads = _flat(grads)
    for path, trains in mask.items():
        if not trains:
            assert not np.any(np.asarray(grads[path])), path
    for pattern in (r"vlm/visual/.*/lora_b", r"vlm/language_model/.*/lora_b", r"readout_embedding",
                    r"phase_head/kernel", r"comp_head/kernel", r"fail_head/kernel",
                    r"fusion_prog/adapter_out/kernel", r"fusion_fail/attention_out/kernel"):
        assert any(np.any(np.asarray(g)) for p, g in grads.items() if re.fullmatch(pattern, p)), pattern
    # The frozen stage-1 branch gets no gradient even without the optimizer's freezing.
    plain = _flat(setup.plain_grad(setup.params, setup.batch))
    branch = [p for p in plain if p.startswith(("branch_visual/", "context_encoder/"))]
    assert branch and all(not np.any(np.asarray(plain[p])) for p in branch)
    assert np.any(np.asarray(plain["vlm/language_model/layers_0/mlp/down_proj/kernel"]))


def test_detach_fail_keeps_the_failure_terms_off_the_vlm(setup):
    """``detach_fail``: the same outputs; the failure terms alone (every other weight 0) give
    the VLM's LoRA and the readout embedding a zero gradient, and still train fusion_fail and
    F_fail; without it they reach the VLM (so the test can fail)."""
    detached = dataclasses.replace(setup.model, config=dataclasses.replace(setup.model.config, detach_fail=True))
    params = _perturbed(setup.params)
    np.testing.assert_array_equal(jax.jit(lambda p, b: detached.apply({"params": p}, *monitor.model_inputs(b)))(
        params, setup.batch)["fail_logits"], setup.forward(params, setup.batch)["fail_logits"])
    fail_only = MonitorLossWeights(lambda_phase=0.0, lambda_comp=0.0, lambda_within=0.0)  # overlap: no pairs here

    def fail_grads(model):
        loss = lambda p: monitor.monitor_loss(p, setup.batch, model, fail_only)[0]  # noqa: E731
        return _flat(jax.jit(jax.grad(loss))(params))

    vlm = re.compile(r"vlm/.*/lora_b|readout_embedding")
    for model, reaches_vlm in ((detached, False), (setup.model, True)):
        grads = fail_grads(model)
        assert any(np.any(np.asarray(g)) for p, g in grads.items() if vlm.fullmatch(p)) == reaches_vlm
        assert np.any(np.asarray(grads["fail_head/kernel"])) and np.any(np.asarray(grads["fusion_fail/adapter_out/kernel"]))
        assert not np.any(np.asarray(grads["phase_head/kernel"]))


def test_unfused_failure_path_reads_the_readout(setup):
    """``fuse_fail=False``: no fusion_fail params; F_fail reads r itself while phase and
    completion keep the fused r~^prog (the same numbers as the fused model with the same
    params); with fusion_fail's residual non-zero the fused model's failure logits differ."""
    unfused = dataclasses.replace(setup.model, config=dataclasses.replace(setup.model.config, fuse_fail=False))
    params = _perturbed(setup.params)
    inputs = monitor.model_inputs(setup.batch)
    own = jax.eval_shape(lambda: unfused.init(jax.random.PRNGKey(0), *inputs))["params"]
    assert "fusion_fail" not in own and "fusion_prog" in own
    without = {key: value for key, value in params.items() if key != "fusion_fail"}
    got = jax.jit(lambda p: unfused.apply({"params": p}, *inputs))(without)
    fused = setup.forward(params, setup.batch)
    np.testing.assert_array_equal(got["fused_fail"], got["readout"])
    head = params["fail_head"]
    np.testing.assert_allclose(got["fail_logits"], (got["readout"] @ head["kernel"] + head["bias"])[..., 0],
                               rtol=1e-5, atol=1e-5)
    for key in ("phase_logits", "comp_logits", "fused_prog"):
        np.testing.assert_array_equal(got[key], fused[key])
    assert np.abs(got["fail_logits"] - fused["fail_logits"]).max() > 1e-3


def test_fusion_dropout_drops_the_residual_in_training_only(setup):
    """``fusion_dropout`` = 0.5: inference (and a loss with ``train=False``) equals the model
    without it exactly; a ``train`` loss drops each element of the residual A(z) + R(r, H) or
    scales it by 2 (checked on r~ - r against inference's residual, 1e-5 of max |r|), differs per rng and
    is reproducible for one rng; a rate of 1 is refused."""
    rate = 0.5
    dropping = dataclasses.replace(setup.model, config=dataclasses.replace(setup.model.config, fusion_dropout=rate))
    params = _perturbed(setup.params)
    inputs = monitor.model_inputs(setup.batch)
    plain = setup.forward(params, setup.batch)
    inference = jax.jit(lambda p: dropping.apply({"params": p}, *inputs))(params)
    for key in ("fused_prog", "fused_fail", "phase_logits"):
        np.testing.assert_array_equal(inference[key], plain[key])
    train = jax.jit(lambda p, rng: dropping.apply({"params": p}, *inputs, train=True, rngs={"dropout": rng}))
    first, second = train(params, jax.random.PRNGKey(1)), train(params, jax.random.PRNGKey(2))
    for key in ("fused_prog", "fused_fail"):
        residual = np.asarray(plain[key] - plain["readout"])
        kept = np.asarray(first[key] - first["readout"])
        large = np.abs(residual) > 1e-3   # perturbed params: the residual reaches the features
        assert large.mean() > 0.9
        tolerance = 1e-5 * max(1.0, float(np.abs(plain["readout"]).max()))   # r~ - r cancels in float32
        dropped = np.isclose(kept[large], 0.0, atol=tolerance)
        assert np.all(dropped | np.isclose(kept[large], residual[large] / (1 - rate), rtol=0, atol=tolerance))
        assert 0.3 < dropped.mean() < 0.7
        assert not np.allclose(first[key], second[key])
    np.testing.assert_array_equal(train(params, jax.random.PRNGKey(1))["fused_fail"], first["fused_fail"])
    losses = {train_: monitor.make_loss_fn(dropping, setup.weights, train=train_) for train_ in (True, False)}
    eval_loss = jax.jit(losses[False])
    np.testing.assert_array_equal(eval_loss(params, setup.batch, jax.random.PRNGKey(1))[0],
                                  eval_loss(params, setup.batch, jax.random.PRNGKey(2))[0])
    train_loss = jax.jit(losses[True])
    assert train_loss(params, setup.batch, jax.random.PRNGKey(1))[0] != train_loss(params, setup.batch,
                                                                                    jax.random.PRNGKey(2))[0]
    with pytest.raises(ValueError, match="fusion_dropout"):
        dataclasses.replace(setup.model.config, fusion_dropout=1.0)


def test_predict_fn_gives_probabilities(setup):
    predict_fn = monitor.make_predict_fn(setup.model, setup.encoder)
    out = predict_fn(setup.params, setup.host)
    logits = setup.outputs()
    np.testing.assert_allclose(out["phase_probs"], jax.nn.softmax(logits["phase_logits"], -1), atol=1e-6)
    np.testing.assert_allclose(out["p_fail"], jax.nn.sigmoid(logits["fail_logits"]), atol=1e-6)
    np.testing.assert_allclose(out["p_comp"], jax.nn.sigmoid(logits["comp_logits"]), atol=1e-6)
    assert out["phase_probs"].shape == (2, H, 7)


def _ordered_windows(setup, ends):
    """``(host, device)`` batches of the windows of one episode ending at ``ends``, laid out as an
    ordered pass does (frame 0 before the episode start)."""
    episode = np.random.default_rng(4).integers(0, 256, (8, C, SIZE, SIZE, 3), dtype=np.uint8)
    times = np.asarray(ends)[:, None] - (H + DELTA - 1) + np.arange(H + DELTA)
    rows = np.arange(len(ends)) % 2                               # the 2 rows of setup.host, repeated
    host = {key: value[rows] for key, value in setup.host.items()}
    host["frames"] = episode[np.clip(times, 0, None)]
    return host, setup.encoder.device_batch(host)


def _perturbed(params, seed=5):
    """``params`` + 0.05 N(0, 1): the zero-init fusion residuals then reach the heads."""
    leaves, tree = jax.tree.flatten(params)
    noise = np.random.default_rng(seed)
    return jax.tree.unflatten(tree, [leaf + 0.05 * noise.standard_normal(leaf.shape).astype(leaf.dtype)
                                     for leaf in leaves])


@pytest.mark.parametrize("ends", [(6, 7), (0, 3)])
def test_distinct_frames_give_the_outputs_of_every_frame(setup, ends):
    """Windows of one episode as an ordered pass lays them out (consecutive; or padded with
    frame 0): each tower on its distinct frames only (the VLM's over the window, the frozen
    one's over all H + D), gathered back, gives the outputs of the towers on every frame (params
    perturbed so the branch's zero-init fusion reaches the heads; atol 1e-5: the same per-image
    computation in a smaller batch). Either tower alone on its distinct frames too."""
    host, batch = _ordered_windows(setup, ends)
    distinct = distinct_inputs(batch["frames"], DELTA, True, ordered=True)
    assert distinct["window_source"].shape == (2 + H - 1,) and distinct["window_index"].shape == (2, H)
    assert distinct["frame_source"].shape == (2 + H + DELTA - 1,)
    params = _perturbed(setup.params)
    every = setup.forward(params, batch)
    assert float(jnp.max(jnp.abs(every["fused_fail"] - every["readout"]))) > 1e-3  # the branch counts
    for keys in (DISTINCT_FRAME_KEYS, WINDOW_FRAME_KEYS, BRANCH_FRAME_KEYS):
        once = setup.forward(params, {**batch, **{key: distinct[key] for key in keys}})
        for key in every:
            np.testing.assert_allclose(once[key], every[key], atol=1e-5, rtol=1e-5, err_msg=f"{keys}: {key}")
    predicted = monitor.make_predict_fn(setup.model, setup.encoder)(params, host)  # takes the distinct path
    np.testing.assert_allclose(predicted["p_fail"], jax.nn.sigmoid(every["fail_logits"]), atol=1e-5)
    with pytest.raises(ValueError, match="window_source and window_index together"):
        setup.model.apply({"params": params}, *monitor.model_inputs(batch),
                          {"window_source": distinct["window_source"]})
    with pytest.raises(ValueError, match="unknown distinct-frame entries"):
        setup.model.apply({"params": params}, *monitor.model_inputs(batch), {"source": distinct["frame_source"]})


def test_distinct_frames_of_training_pairs_give_the_gradients_of_every_frame(setup):
    """A batch of two pairs of overlapping training windows (shift 1, as ``sampling.sft_epoch``
    pairs them; one pair at the episode start): its distinct frames at the training capacity (the
    smallest rung of ``training_capacities`` holding the count) give
    the loss and the gradient of every trainable leaf of every frame (atol 1e-5 relative to
    the largest entry): the tokens of a shared frame gather the gradient of both windows."""
    _, batch = _ordered_windows(setup, (2, 3, 6, 7))
    distinct = distinct_inputs(batch["frames"], DELTA, True, ordered=False)
    # frames 0..7 of the episode: 8 distinct of the 16 window frames and of all 24 (rungs 12 and 18)
    assert distinct["window_source"].shape == (12,) and distinct["frame_source"].shape == (18,)
    params = _perturbed(setup.params)
    (loss_every, _), grad_every = setup.grad(params, batch)
    (loss_once, _), grad_once = setup.grad(params, {**batch, **distinct})
    np.testing.assert_allclose(float(loss_once), float(loss_every), rtol=1e-5)
    every, once = _flat(grad_every), _flat(grad_once)
    trained = [path for path, trains in _flat(setup.mask).items() if trains]
    assert any("visual" in path for path in trained)  # the gradient crosses the VLM tower's gather
    for path in trained:
        scale = max(float(np.max(np.abs(every[path]))), 1e-6)
        np.testing.assert_allclose(np.asarray(once[path]) / scale, np.asarray(every[path]) / scale,
                                   atol=1e-5, err_msg=path)


def test_distinct_frames_sharded_over_the_batch(setup):
    """Rows split over 2 devices and the sources padded to a multiple of 2 (as validation shards
    them): the gathers cross the shards and give the one-device outputs (atol 1e-5)."""
    if jax.device_count() < 2:
        pytest.skip("needs 2 devices (tests/conftest.py simulates 8 CPU devices)")
    _, batch = _ordered_windows(setup, (6, 7))
    distinct = distinct_inputs(batch["frames"], DELTA, True, ordered=True, multiple=2)
    assert distinct["window_source"].shape == (6,)  # 5 distinct window frames, one slot of padding
    assert distinct["frame_source"].shape == (8,)   # 7 distinct frames, one slot of padding
    params = _perturbed(setup.params)
    mesh = jax.make_mesh((2,), ("data",), axis_types=(jax.sharding.AxisType.Auto,), devices=jax.devices()[:2])
    rows = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))
    sharded = jax.device_put({**batch, **distinct}, rows)
    assert len(sharded["frame_source"].sharding.device_set) == 2
    every, split = setup.forward(params, batch), setup.forward(params, sharded)
    for key in every:
        np.testing.assert_allclose(split[key], every[key], atol=1e-5, rtol=1e-5, err_msg=key)


def test_robomonitor_init_from_a_stage1_export(setup, tmp_path):
    """E_theta (base + stage-1 LoRA, merged) -> vlm/visual and branch_visual; C_phi -> context_encoder."""
    stage1_qwen = _qwen_config(VISION_LORA_TARGETS)
    rng = jax.random.PRNGKey(1)
    visual = init_lora({"visual": setup.params["branch_visual"]}, stage1_qwen.lora, rng)["visual"]
    visual = jax.tree_util.tree_map_with_path(
        lambda path, x: jax.random.normal(rng, x.shape) * 0.1 if path[-1].key == "lora_b" else x, visual)
    context_encoder = jax.tree.map(lambda x: x + 0.5, setup.params["context_encoder"])
    export = export_pretrained_branch(str(tmp_path / "export"), {"visual": visual, "context_encoder": context_encoder},
                                      build_pretrain_model(setup.pretrain_config, stage1_qwen), stage1_qwen)
    branch = load_pretrained_branch(export)
    params = monitor.load_pretrained_into(setup.params, branch)
    merged = _flat(merge_lora(visual, stage1_qwen.lora))
    vlm_visual, frozen = _flat(params["vlm"]["visual"]), _flat(params["branch_visual"])
    for path, value in merged.items():
        np.testing.assert_array_equal(frozen[path], value)
        np.testing.assert_array_equal(vlm_visual[path], value)
    assert any(np.any(merged[p] != _flat(setup.params["branch_visual"])[p]) for p in merged)
    lora = {p: v for p, v in vlm_visual.items() if "lora_" in p}
    assert lora and all(np.array_equal(v, _flat(setup.params["vlm"]["visual"])[p]) for p, v in lora.items())
    jax.tree.map(np.testing.assert_array_equal, params["context_encoder"], context_encoder)
    with pytest.raises(ValueError, match="shape"):
        bad = dict(branch.params, context_encoder=jax.tree.map(lambda x: x[..., :1], branch.params["context_encoder"]))
        monitor.load_pretrained_into(setup.params, type(branch)(branch.model, branch.qwen_config, bad, {}))


def test_bad_inputs_name_the_field(setup):
    batch = dict(setup.batch)
    batch["frames"] = batch["frames"][:, 1:]
    with pytest.raises(ValueError, match="frames must be"):
        setup.model.apply({"params": setup.params}, *monitor.model_inputs(batch))
    with pytest.raises(KeyError, match="position_ids"):
        monitor.model_inputs({k: v for k, v in setup.batch.items() if k != "position_ids"})
    with pytest.raises(ValueError, match="pad_mask"):
        setup.encoder.encode(setup.host["instruction"], np.ones((2, H + 1), bool))
