"""File layouts the commands share: the run folder (:mod:`stvo.io.run_dir`)."""
