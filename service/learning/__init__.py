"""patchflow.service.learning: the learned scorer's runs on disk. `training` holds REINFORCE,
supervised pre-training and the resumable supervised loop, `adaptation` the per-scene adaptation
on pseudo-labels of a job's own scene (`patchflow adapt`), `datasets` the training-set readers
(MVSNet layouts, RGB-D sequences, synthetic pre-training sources), `checkpoints` the atomic
checkpoint files, and `evaluation` the evaluation of clouds and depth maps against ground truth
read from files (`patchflow eval`). The pure training maths stay in patchflow.pipeline."""
