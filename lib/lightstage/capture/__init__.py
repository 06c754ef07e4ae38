"""capture: reading what a light stage recorded (the paper's section 3.1).

Modules: ``manifest`` (a capture: its cameras, lights, exposures and frames, validated against
the capture format), ``response`` (camera response curves from exposure series), ``lightcal``
(light directions from a mirror sphere), ``photometric`` (photometric-stereo sets imported as
captures), ``matte_region`` (the part of the sphere that shows environment matting's
patterns, and its backdrop coordinates).

Rules: a capture is read, never written over (``photometric`` writes a new one through
:mod:`lightstage.core.writer`); frames are read on demand; a capture that breaks the format
raises :class:`~lightstage.core.errors.CaptureError` naming the manifest or the frame.
Imports core only.
"""
