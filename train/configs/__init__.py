"""Experiment configs, one file per experiment (`get_config(size)`); sizes in `common`."""
