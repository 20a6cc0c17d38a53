"""Classical reconstruction: the shift-and-add projector, the iterative-method frame and the trivial baselines."""
