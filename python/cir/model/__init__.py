"""cir.model"""
