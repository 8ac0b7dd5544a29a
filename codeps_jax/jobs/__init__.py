"""The jobs the command line runs: pretraining (`pretrain`), prediction on files (`predict`),
repeated paired runs (`study`) and the demo (`demo`)."""
