"""Training machinery shared by both stages (``launch/pretrain.py``, ``launch/monitor.py``).

Small composable pieces, not a framework; ``tests/toy_run.py`` is a complete, tested user::

    distributed.maybe_initialize_distributed()
    mesh = setup.make_mesh(config.mesh, config.num_devices)
    with jax.set_mesh(mesh), nn.logical_axis_rules(rules):
        run = setup.make_setup(init_params, rng, config.optim, config.total_steps, mesh, rules)
        result = loop.train(workdir, run, loop.LoopConfig.from_config(config), loss_fn=loss_fn,
                            data=iterator, init_state=lambda: state.init_train_state(
                                init_params, run.optimizer.tx, rng, run.shardings),
                            evaluate=..., on_finish=...)

``setup``: abstract params -> optimizer (``optim``) -> state shardings (``state``) -> batch
sharding (``step``). ``loop``: the one loop (``step`` train step, ``checkpoint.Checkpointer``
resume / SIGTERM / best, ``metrics_writer``), with evaluation, after-step and on-finish hooks.
"""
