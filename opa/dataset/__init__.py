"""The perturbation-replay dataset: the file format (`format`) and recording / replaying episodes (`record`)."""
