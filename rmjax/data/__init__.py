"""rmjax trajectory data: the schema, checks, statistics, label budgets and the input pipelines.

  schema      RLDS keys, the phase vocabulary, the in-memory ``Episode``
  validation  ``validate_episode`` / ``EpisodeError`` (errors name the episode and field)
  statistics  state/action statistics stored beside the data
  budgets     label-budget manifests (``label_budgets.json``)
  config      ``DataConfig`` (one pipeline) and ``DatasetSpec`` (key mapping of a dataset)
  reader      random access to an RLDS split and the one-time checking scan
  sampling    deterministic example plans (order, resume, host slices)
  pipeline    ``make_pretrain_iterator``, ``make_sft_iterator``, ``make_eval_iterator``,
              ``global_batch``
"""
