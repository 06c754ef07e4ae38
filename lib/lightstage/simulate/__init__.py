"""simulate: a virtual light stage that writes captures with their ground truth, to test
every stage against answers computed independently.

Modules, in data order: ``materials`` (skin on the head, cloth on the torso), ``scene`` (the
subject and its Embree scene), ``interreflection`` (one bounce from the clothing), ``render``
(what each pixel sees under each light), ``optics`` (the backdrop, directly or through a glass
or chrome sphere), ``artifacts`` (what a real rig adds), ``truth`` (ground-truth maps and
renders), ``stage`` (a capture on disk).

Rules: the physics is the library's own (``core.brdf``, ``core.skin``), under the capture
format's frames and radiometric convention; it imports core and capture only, and no other
package imports it.
"""
