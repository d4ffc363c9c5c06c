"""Feature algorithms on arrays, free of workspace and stage concerns: SIFT extraction
(:mod:`.sift`), descriptor matching (:mod:`.matching`), pair selection (:mod:`.pairs`) and
two-view verification (:mod:`.verification`). The stages ``detect`` and ``match`` read and
write the files around them."""
