"""Bringing users' data into rmjax: recordings -> RLDS (``recordings``), and key mappings of
existing RLDS datasets (``dataset_specs``) that the pipelines read directly."""
