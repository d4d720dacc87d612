"""The experiment programs (``python -m experiments.<name>``)."""
