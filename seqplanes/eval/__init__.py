"""seqplanes.eval"""
