"""cir.train"""
