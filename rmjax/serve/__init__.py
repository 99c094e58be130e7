"""Serving a trained monitor: bundle export/loading, streaming monitors, the HTTP service.

Public API::

  rmjax.serve.bundle.export_bundle(out_dir, model=, encoder=, params=, config=, ...) -> path
  rmjax.serve.bundle.load_bundle(path) -> Bundle          (verifies every checksum, hashing once)
  rmjax.serve.StreamingMonitor.load(path) / StreamingMonitor(bundle, engine=DirectEngine | BatchingEngine)
      .reset(instruction); .step({camera: uint8 [h, w, 3], any h, w}) -> {phase, phase_probs, p_fail, p_comp, ...}
  rmjax.serve.WindowMonitor: the same, recomputing the whole window every step (reference)
  rmjax.serve.http.make_server(bundle, host, port) -> ThreadingHTTPServer
  rmjax.serve.replay.read_rlds_episode / read_videos / replay_episode

Loading a bundle imports no training code (``rmjax.models.monitor``, ``rmjax.serve.steps``,
``configs``, ``launch``, ``rmjax.train``, optax) and builds no Flax module: device work runs
through the deserialised ``jax.export`` functions; the host side is the prompt encoder
(``rmjax.models.prompt``: tokenizer + MRoPE positions; importing its config module also
imports the ``rmjax.models.qwen3_vl`` package, which is never applied).
"""

from rmjax.serve.bundle import Bundle, BundleError, load_bundle
from rmjax.serve.streaming import (BatchingEngine, DirectEngine, FrameError, InstructionError, SessionError,
                                   StreamingMonitor, WindowMonitor)

__all__ = ["BatchingEngine", "Bundle", "BundleError", "DirectEngine", "FrameError", "InstructionError", "SessionError",
           "StreamingMonitor", "WindowMonitor", "load_bundle"]
