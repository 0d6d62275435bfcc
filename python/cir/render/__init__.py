"""cir.render"""
