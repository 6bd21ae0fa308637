"""seqplanes.train"""
