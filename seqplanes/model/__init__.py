"""seqplanes.model"""
