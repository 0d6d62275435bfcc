"""cir.data"""
