"""Files: the HDF5 sequence format (:mod:`.sequence`), the outputs of a run as sinks (:mod:`.results`), the
importers of raw recordings (:mod:`.importers`, one module per source format) and ``pdr-import``'s library entry
point (:mod:`.importing`)."""
