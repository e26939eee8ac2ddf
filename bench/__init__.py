"""``servoplan bench``: the performance record. One module per section; ``bench.runner`` runs them."""
