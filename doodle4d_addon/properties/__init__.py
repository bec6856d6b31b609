"""The add-on's Blender properties: the scene's settings and the run state (``groups``, their
property factories shared with the operators), and the requests a job builds from them
(``job_requests``)."""
