"""Training machinery shared by both stages (``launch/pretrain.py``, ``launch/sft.py``).

Small composable pieces, not a framework. A launch script's main (``tests/_toy_train.py`` is
a complete, tested one)::

    distributed.maybe_initialize_distributed()
    mesh = sharding.make_mesh(dict(config.mesh))
    rules = sharding.rules_from_config(config.sharding.rules)
    with jax.set_mesh(mesh), nn.logical_axis_rules(rules):
        abstract_params = jax.eval_shape(init_params, rng)          # nn.Partitioned leaves
        optimizer = optim.make_optimizer(config.optim, abstract_params, config.total_steps)
        shardings = state.state_shardings(abstract_params, optimizer.tx, mesh, rules)
        ckpt = checkpoint.Checkpointer(workdir, save_every=config.checkpoint_every,
                                       keep=config.keep_checkpoints)
        target = state.abstract_train_state(abstract_params, optimizer.tx, shardings)
        restored = ckpt.restore_latest(target)
        if restored is None:
            train_state = state.init_train_state(init_params, optimizer.tx, rng, shardings)
            data_state = {"next_batch": 0}                           # any JSON dict
        else:
            train_state, data_state = restored
        batch_sharding = step.batch_sharding(mesh, rules)
        train_step = step.make_train_step(loss_fn, optimizer, shardings, batch_sharding)
        writer = metrics_writer.MetricsWriter(workdir, total_steps=..., batch_size=...,
                                              resume_step=int(train_state.step))
        for each step:
            train_state, metrics = train_step(train_state, step.shard_batch(batch, batch_sharding))
            writer.write(step, metrics) every log_every; ckpt.save(step, train_state, data_state)
            if ckpt.should_stop(step): ckpt.save(step, ..., force=True); break
        ckpt.save(total_steps, ..., force=True); ckpt.wait_until_finished(); ckpt.close(); writer.close()
"""
