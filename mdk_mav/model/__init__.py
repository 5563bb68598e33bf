"""Forecasting models (MDK and the baselines), their numpy kernels, features, metrics and checkpoints.

A model exposes its prediction and its loss; it knows no training pipeline (mdk_mav/training/).
"""
