"""What a run keeps on disk: network variables with their architecture (`checkpoint`), a whole
online run or pretraining (`run_state`), and the official PyTorch weights read in (`convert`)."""
