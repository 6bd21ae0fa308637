"""seqplanes.fusion"""
