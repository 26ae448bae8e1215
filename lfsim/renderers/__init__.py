"""Particle fields -> raw light-field images: the Mitsuba scene and plugins (:mod:`.scene`,
:mod:`.plugins`, :mod:`.mitsuba_env`), the render kernels (:mod:`.render`), the exact analytic
tracer (:mod:`.analytic`, with its band workers :mod:`.forkpool`) and the diffraction-limited
particle image (:mod:`.diffraction`)."""
