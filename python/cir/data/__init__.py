"""cir.data: object models, BOP datasets (read/write), results files, synthetic data, crops.

Modules are imported on use (``from cir.data.bop import BopDataset``) so that
importing :mod:`cir.data` stays light.
"""
