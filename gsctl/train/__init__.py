"""Training: the trainer, its actors, checkpoints, replay files, pretraining and logs."""
