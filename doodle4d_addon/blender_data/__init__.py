"""What writes and reads Blender data: Curve (``objects``) and Grease Pencil (``pencil``) sketch
objects and what they share (``object_data``: materials, the stored document), and the documents
read back from objects (``documents``)."""
