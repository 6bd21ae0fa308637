"""seqplanes.synth"""
