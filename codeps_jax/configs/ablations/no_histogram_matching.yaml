# Ablation 'no_histogram_matching' (not in the paper): source-replay triplets enter the batch as
# they are instead of histogram-matched to the online frame; the mixing's style transfer (each
# mix's source image matched to its own target image) stays. The same engine, another config.
base: ../cityscapes_to_kitti360.yaml
method: no_histogram_matching
adapt: {histogram_matching: false}
