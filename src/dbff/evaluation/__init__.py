"""Judging completions: the metrics, Table I against the input and the NN fill, paired intervals, ablations."""
