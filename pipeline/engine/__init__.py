"""The engine: the stage registry (:mod:`.dag`), the runner that owns I/O, ordering and
caching (:mod:`.runner`, :mod:`.cache`, :mod:`.fsutil`), the scene (:mod:`.scene`), the
input-strictness policy (:mod:`.strictness`) and the build entry point (:mod:`.build`)."""
