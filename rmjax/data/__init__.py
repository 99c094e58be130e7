"""rmjax trajectory data: the schema, checks, statistics, label budgets and the input pipelines.

  schema      RLDS keys, the phase vocabulary, the in-memory ``Episode``
  validation  ``validate_episode`` / ``EpisodeError`` (errors name the episode and field)
  statistics  state/action statistics stored beside the data
  budgets     label-budget manifests (``label_budgets.json``)
  config      ``DataConfig`` (one pipeline), ``DatasetSpec`` (key mapping of a dataset, or its
              JSON file: ``load_dataset_spec``) and ``MixtureMember`` (a weighted dataset)
  records     TFRecord / tf.train.Example bytes: headers, ranged reads (etils.epath), layouts
  index       the episode index written beside the data (start-up without a scan)
  reader      random access to an RLDS split, the table from the index or the checking scan
  sampling    deterministic example plans (order, resume, host slices, weighted mixtures)
  frame_cache decoded frames kept between the windows that show them (LRU, bounded in bytes)
  pipeline    ``make_pretrain_iterator``, ``make_sft_iterator``, ``make_eval_iterator``,
              ``global_batch``
  distinct    the distinct frames of a batch of windows (each encoded once in ordered passes)
"""
