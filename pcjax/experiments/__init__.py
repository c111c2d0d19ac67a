"""Experiments on the built-in synthetic benchmark (python -m pcjax.experiments.<name>)."""
