"""Loaders and writers: rigs (our .npz, ICT FaceKit folders, OBJ folders) and OBJ meshes."""
