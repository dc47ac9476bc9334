"""Flood/damage classifiers: backbones, datasets (LADI, class folders, FloodNet, simulated
flights), the paper's LADI label schemes, training and model files.

Heavy imports (torch) happen inside the sub-modules, so ``import damagemap.classify`` is cheap.
"""
