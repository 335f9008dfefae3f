"""Every file product of fusion: the only place in fusion that writes HDF5, VTK and PNG files.

Modules
-------
hdf5    :func:`~fusion.products.hdf5.dataset` (the one "dataset with units" helper) and
        :func:`~fusion.products.hdf5.h5_target` (a path written atomically, or an open group)
vtk     pyvista set off screen, :func:`~fusion.products.vtk.save_mesh` (atomic ``.vtp``/``.vti``)
png     the one matplotlib set-up (Agg) and :func:`~fusion.products.png.save_png` used by every
        figure; :func:`~fusion.products.png.save_bmode_png`
leak    leak-map products: top-view and 3-D PNGs, gates / grid / outlets ``.vtp``, the ``/leak_map``
        HDF5 group
debris  debris-map products: ``.vti``, ``.vtp``, the ``/debris`` HDF5 group, the 3-D render
uvp     the ``rhinous uvp`` flow map: HDF5 and quiver PNG

JSON and text files go through :mod:`acquisition.files` (``write_json``, ``write_text``), and
every file here through its :func:`acquisition.files.atomic_path`: a reader or a crash sees the
old file or the new one, never a half-written product. The domain packages (``fusion.leak``,
``fusion.debris``) hold arrays and records only; the writers import them, never the other way
round.
"""
