"""The XDMF file beside a run file (``run.xmf``), for ParaView: a temporal collection of
Polyvertex grids whose data items point into the HDF5 file through hyperslabs."""
from __future__ import annotations

import xml.etree.ElementTree as ET

import h5py


def _dtype_attrs(ds) -> dict:
    """XDMF NumberType/Precision of an HDF5 dataset."""
    kind, size = ds.dtype.kind, ds.dtype.itemsize
    if kind == "f":
        number = "Float"
    elif kind == "i":
        number = "Char" if size == 1 else "Int"
    elif kind in "ub":
        number = "UChar" if size == 1 else "UInt"
    else:
        raise ValueError(f"no XDMF number type for {ds.name} ({ds.dtype})")
    return {"NumberType": number, "Precision": str(size)}


def xdmf_text(f: h5py.File, h5name: str) -> str:
    """XDMF 2 text for the snapshots of an open run file: a temporal collection of Polyvertex
    grids (one vertex cell per particle), each data item a hyperslab of /snapshots/<field>."""
    n, d = int(f.attrs["particles"]), int(f.attrs["dim"])
    root = ET.Element("Xdmf", Version="2.0")
    domain = ET.SubElement(root, "Domain")
    coll = ET.SubElement(domain, "Grid", Name="particles", GridType="Collection",
                         CollectionType="Temporal")
    snaps = f["snapshots"]
    count = len(snaps["step"]) if "step" in snaps else 0
    steps = snaps["step"][()] if count else []
    times = snaps["time"][()] if count else []

    def hdf_item(parent, ds, path):
        item = ET.SubElement(parent, "DataItem", Format="HDF",
                             Dimensions=" ".join(map(str, ds.shape)), **_dtype_attrs(ds))
        item.text = f"{h5name}:{path}"
        return item

    def slab(parent, name, i):
        ds = snaps[name]
        shape = ds.shape                         # (S, n, ...)
        r = len(shape)
        start = [i] + [0] * (r - 1)
        stride = [1] * r
        cnt = [1] + list(shape[1:])
        outer = ET.SubElement(parent, "DataItem", ItemType="HyperSlab", Type="HyperSlab",
                              Dimensions=" ".join(map(str, cnt)))
        sel = ET.SubElement(outer, "DataItem", Dimensions=f"3 {r}", Format="XML")
        sel.text = " ".join(map(str, start + stride + cnt))
        hdf_item(outer, ds, f"/snapshots/{name}")

    # Attributes a ParaView user expects to colour by; AttributeType from the trailing shape.
    fields = [k for k in ("v", "stress", "plastic_strain", "temperature", "stuck") if k in snaps]
    fields += sorted(k for k in snaps if k not in fields + ["x", "step", "time"]
                     and snaps[k].ndim >= 2 and snaps[k].shape[1] == n)
    for i in range(count):
        g = ET.SubElement(coll, "Grid", Name=f"step_{int(steps[i]):08d}", GridType="Uniform")
        ET.SubElement(g, "Time", Value=repr(float(times[i])))
        topo = ET.SubElement(g, "Topology", TopologyType="Polyvertex", NumberOfElements=str(n),
                             NodesPerElement="1")
        hdf_item(topo, f["particles/connectivity"], "/particles/connectivity")
        geo = ET.SubElement(g, "Geometry", GeometryType="XYZ" if d == 3 else "XY")
        slab(geo, "x", i)
        for name in fields:
            ds = snaps[name]
            tail = ds.shape[2:]
            kind = ("Scalar" if tail == () else "Vector" if tail == (d,) and d == 3
                    else "Tensor" if tail == (3, 3) else None)
            if kind is None:                 # 2D vectors/tensors: ParaView takes them as arrays
                kind = "Matrix"
            a = ET.SubElement(g, "Attribute", Name="velocity" if name == "v" else name,
                              AttributeType=kind, Center="Node")
            slab(a, name, i)
        for name in ("body", "surface", "fixed"):
            ds = f[f"particles/{name}"]
            a = ET.SubElement(g, "Attribute", Name=name, AttributeType="Scalar", Center="Node")
            hdf_item(a, ds, f"/particles/{name}")
    ET.indent(root)
    return ('<?xml version="1.0" ?>\n<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>\n'
            + ET.tostring(root, encoding="unicode") + "\n")
