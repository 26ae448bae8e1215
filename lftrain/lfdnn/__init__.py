"""The LF-DNN: the network (:mod:`.model`), its hybrid loss (:mod:`.loss`), training settings
(:mod:`.settings`), the run record every checkpoint carries (:mod:`.run`), checkpoints and model
folders (:mod:`.checkpoint`), training (:mod:`.fit`, :mod:`.distributed`) and reconstruction of
volumes from raw images (:mod:`.reconstruct`)."""
