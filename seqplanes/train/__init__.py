"""Training of the PlaneRecTR++ network: Hungarian matching (``matcher``), losses (``losses``), augmentation
(``augment``) and the resumable, optionally distributed loop behind ``seqplanes train`` (``loop``)."""
