"""The simulated cell: the plant (ground truth), episodes, the campaign and the figures."""
