"""The one episode loop shared by training, evaluation and the benchmark."""
