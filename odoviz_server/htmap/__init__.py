"""HTMap results core: byte-exact readers and writers of HTMap's output files, ground-truth loops,
HTMap's precision/recall protocol and location statistics, and the viewer overlay
(docs/htmap_reference.md §2, §4)."""
