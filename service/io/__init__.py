"""Files in and out: dataset readers, trajectory files, plots and the training recipes' data."""
