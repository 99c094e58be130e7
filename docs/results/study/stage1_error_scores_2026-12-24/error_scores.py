"""The stage-1 heads' errors as failure scores, per step of a benchmark split (a diagnostic).

    python error_scores.py SPLIT STAGE1_WORKDIR DATA_DIR OUT.json [--episodes=N]
    python error_scores.py --summarise OUT.json WINDOW
    (as run: test /work/study_runs/stage1_full /work/data/mw_paper, windows 3, 6, 12; the stage-1
    checkpoint of step 1500, whose export the study's RoboMonitor runs start from)

Per step j of every episode (commands and state normalised by the pre-training corpus's statistics,
z_j = C_phi(E_theta(o_{j - delta}), E_theta(o_j))):

  inverse[tau]  [T, A]  |I_omega(z_j - z_{j - tau}, tau) - a_{j-tau:j}| averaged over the tau
                        commands, per action dim (tau = 2, 4, 8);
  pred[tau]     [T, C]  l_feat (eq. 4) between P_psi's prediction of E_0(o_j) from the pair
                        (j - tau - delta, j - tau), s_{j - tau} and a_{j-tau:j}, and E_0(o_j), per
                        camera, averaged over its tokens (tau = 2, 4);
  copy[tau]     [T, C]  the same distance between E_0(o_{j - tau}) and E_0(o_j) (the frame change).

``--summarise`` prints, per score, how many failure episodes of each injected type exceed (within
WINDOW steps of the onset) the third-largest score of the 25 nominal episodes (about 0.1 false
alarms per nominal episode), with the median after the onset and before it.
"""
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import tensorflow as tf
import tensorflow_datasets as tfds

from rmjax.data import schema, statistics
from rmjax.data.pipeline import resize_frames
from rmjax.losses.pretrain import feature_distance
from rmjax.models import pretrain as P

INVERSE_TAUS, PREDICTION_TAUS, CHUNK = (2, 4, 8), (2, 4), 32


def episodes(split, data, cameras, size):
    """(metadata, actions [T, A], state [T, S], failure [T], frames uint8 [T, C, size, size, 3])."""
    builder = tfds.builder_from_directory(f"{data}/{split}/1.0.0")
    decoders = {"steps": {"observation": {f"image_{c}": tfds.decode.SkipDecoding() for c in cameras}}}
    for episode in tfds.as_numpy(builder.as_dataset(split=split, decoders=decoders)):
        rows = list(episode["steps"])
        frames = np.stack([resize_frames(tf.stack([tf.io.decode_png(r["observation"][f"image_{c}"], channels=3)
                                                   for r in rows]), (size, size)).numpy() for c in cameras], 1)
        yield (episode["episode_metadata"], np.stack([r["action"] for r in rows]),
               np.stack([r["observation"][schema.STATE_KEY] for r in rows]).astype(np.float32),
               np.array([r["failure"] for r in rows]), frames)


def score(split, stage1, data, out_path, limit=None):
    branch = P.load_pretrained_branch(stage1 + "/export")
    model, config = branch.model, branch.model.config
    params = ocp.StandardCheckpointer().restore(stage1 + "/checkpoints/1500/state")["params"]
    stats = statistics.load_statistics(f"{data}/pretrain/1.0.0")   # the corpus stage 1 was normalised with
    cameras, size, delta = branch.metadata["cameras"], branch.metadata["image_size"], branch.metadata["delta"]
    summary = jax.jit(lambda pairs: P.encode_context(model, branch.params, pairs)[1])
    inverse_head = P.InverseDynamics(config)
    inverse = jax.jit(lambda dz, tau: inverse_head.apply({"params": params["inverse_dynamics"]}, dz, tau))

    @jax.jit
    def prediction_errors(batch):
        args, grid_hw = P.model_inputs(model, batch, jax.random.PRNGKey(0))
        targets = P.target_features(model, params, args[0], args[1], grid_hw)          # [B, 2, C, N, Do]
        future = model.apply({"params": params}, *args, grid_hw=grid_hw)["future"]
        return feature_distance(future, targets[:, 1]).mean(-1), feature_distance(targets[:, 0], targets[:, 1]).mean(-1)

    out = {}
    for number, (meta, actions, state, failure, frames) in enumerate(episodes(split, data, cameras, size)):
        if limit is not None and number >= limit:
            break
        steps = len(actions)
        commands, state = statistics.normalize(actions, stats["action"]), statistics.normalize(state, stats["state"])
        pair = lambda j: np.stack([frames[np.maximum(j - delta, 0)], frames[j]], 1)  # noqa: E731
        z = np.concatenate([np.asarray(summary(jnp.asarray(pair(np.arange(s, min(s + 64, steps))))))
                            for s in range(0, steps, 64)])
        record = {"inverse": {}, "pred": {}, "copy": {}}
        for tau in INVERSE_TAUS:
            j = np.arange(tau, steps)
            predicted = np.asarray(inverse(jnp.asarray(z[j] - z[j - tau]), jnp.full(len(j), tau, jnp.int32)))[:, :tau]
            recorded = np.stack([commands[i - tau:i] for i in j])
            record["inverse"][tau] = np.concatenate([np.full((tau, commands.shape[1]), np.nan),
                                                     np.abs(predicted - recorded).mean(1)]).tolist()
        for tau in PREDICTION_TAUS:
            pred, copy = np.full((steps, len(cameras)), np.nan), np.full((steps, len(cameras)), np.nan)
            for start in range(tau, steps, CHUNK):
                j = np.arange(start, min(start + CHUNK, steps))
                window = np.zeros((len(j), config.tau_max, commands.shape[1]), np.float32)
                mask = np.zeros((len(j), config.tau_max), bool)
                for row, i in enumerate(j):
                    window[row, :tau], mask[row, :tau] = commands[i - tau:i], True
                batch = dict(context_images=pair(j - tau), future_images=pair(j), state=state[j - tau],
                             actions=window, action_mask=mask, tau=np.full(len(j), tau, np.int32))
                pred[j], copy[j] = (np.asarray(value) for value in prediction_errors(batch))
            record["pred"][tau], record["copy"][tau] = pred.tolist(), copy.tolist()
        out[meta["episode_id"].decode()] = dict(task=meta["task"].decode(), type=meta["failure_type"].decode(),
                                                onset=int(np.argmax(failure)) if failure.any() else -1, **record)
        print(meta["episode_id"].decode(), meta["failure_type"].decode(), steps, flush=True)
    json.dump(out, open(out_path, "w"))


SCORES = {  # name -> (key, per-step reduction of a [T, A] or [T, C] array)
    "inverse xyz": ("inverse", lambda r: r[:, :3].mean(1)), "inverse gripper": ("inverse", lambda r: r[:, 3]),
    "inverse all": ("inverse", lambda r: r.mean(1)),
    "prediction mean": ("pred", lambda r: r.mean(1)), "prediction max": ("pred", lambda r: r.max(1)),
    "prediction corner4": ("pred", lambda r: r[:, 0]),
    "prediction / copy": ("ratio", None), "copy": ("copy", lambda r: r.mean(1)),
}


def summarise(path, window):
    scored = json.load(open(path))
    for name, (key, reduce) in SCORES.items():
        for tau in (INVERSE_TAUS if key == "inverse" else PREDICTION_TAUS):
            nominal, by_type = [], {}
            for e in scored.values():
                if key == "ratio":
                    values = (np.array(e["pred"][str(tau)], float) / np.maximum(np.array(e["copy"][str(tau)], float), 1e-3)).mean(1)
                else:
                    values = reduce(np.array(e[key][str(tau)], float))
                if e["onset"] < 0:
                    nominal.append(np.nanmax(values))
                    continue
                after, before = values[e["onset"]:e["onset"] + window], values[:e["onset"]]
                by_type.setdefault(e["type"], []).append(
                    (np.nanmax(after) if np.isfinite(after).any() else np.nan,
                     np.nanmax(before) if np.isfinite(before).any() else np.nan))
            threshold = np.sort(nominal)[-3]
            parts = [f"{kind} {int(np.sum(np.array(v)[:, 0] > threshold))}/{len(v)} "
                     f"(after {np.nanmedian(np.array(v)[:, 0]):.2f}, before {np.nanmedian(np.array(v)[:, 1]):.2f})"
                     for kind, v in sorted(by_type.items())]
            print(f"{name}, tau {tau}: nominal max median {np.median(nominal):.2f}, threshold {threshold:.2f}: "
                  + "; ".join(parts))


if __name__ == "__main__":
    if sys.argv[1] == "--summarise":
        summarise(sys.argv[2], int(sys.argv[3]))
    else:
        limit = next((int(a.split("=")[1]) for a in sys.argv[5:] if a.startswith("--episodes=")), None)
        score(*sys.argv[1:5], limit=limit)
