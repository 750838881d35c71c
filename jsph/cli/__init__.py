"""The command line: `jsph` and `python -m jsph` (`cli`), the batch commands (`cli_batch`) and the
plots (`plot`)."""
