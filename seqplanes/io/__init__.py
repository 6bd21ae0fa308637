"""seqplanes.io"""
