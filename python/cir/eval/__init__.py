"""cir.eval"""
