"""Results as files: Markdown tables and JSON (`tables`), colour maps and pictures (`pictures`),
the curve over frames, TensorBoard and a run's whole report (`plots`)."""
