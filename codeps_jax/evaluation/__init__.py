"""Scoring: metric accumulators (`metrics`) and the paper's protocols 1-3 (`protocols`)."""
