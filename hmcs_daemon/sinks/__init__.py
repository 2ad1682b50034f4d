"""Outputs of the pipeline: Rerun, raw recorder, CSV."""
