"""Input data: RLDS/TFDS datasets -> model batches (geovla_jax/shared/batch.py contract).

The trainer's API: train_batches.make_train_iterator, dataset_statistics.load_or_compute_statistics,
order_plan.data_state / check_data_state, mixture.dataset_entries, tokenizer.config_tokenizer.

  mixture             config.data.datasets -> entries (name, weight, feature map) and their RLDS sources
  dataset_statistics  one scan per dataset -> statistics and index, cached as JSON under its fingerprint
  order               the data order as a pure function of (seed, step): shares by frames, file order, blocks
  order_plan          the order resolved for one process from config and datasets; its identity for checkpoints
  train_batches       the plan -> tf.data -> numpy batches (windows, mixing, prompts, normalisation)
  tfds_dir            a prepared TFDS dataset directory through tf.io.gfile (local, gs://, ...)
  rlds                one dataset -> frames (feature maps, the reader of an order, per-frame decoding through
                      geovla_jax/shared/transforms.py, the policy's own transforms)
  bad_records         corrupt data met mid-run: the record or frame at fault, and what a run skips
                      (config.data.bad_records: 'fail' names it, 'skip' masks its rows and counts them)
  normalization       actions <-> [-1, 1] from dataset statistics (the policy un-normalises with it)
  tokenizer           instruction -> prompt ids (Llama SentencePiece or bytes)
  rlds_writer         episodes -> a TFDS dataset in the geovla RLDS format (used by sim/tools/generate.py)
  synthetic           batches of the same structure without TensorFlow (tests, accelerator benchmarks)
  in_memory           episodes held in memory -> batches without TensorFlow (accelerator hosts, studies)
  toy_episodes        tiny episodes whose values name their origin (tests, loader benchmark)
"""
