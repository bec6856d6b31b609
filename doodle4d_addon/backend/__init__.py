"""The backend Python and the processes the add-on starts in it: the worker's client
(``worker_client``), the backend's install (``install``) and what it installs (``requirements``).
No bpy."""
