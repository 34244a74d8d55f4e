"""Torch implementation of the QMIX learner."""
