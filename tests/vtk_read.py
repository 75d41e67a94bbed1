"""Independent VTK reader for the tests: prints, as JSON, the point and cell counts and the
point-data arrays (name, components, tuples) of each .vtp file given."""
import json
import sys

import vtk  # the official VTK package from PyPI

errors = []


def on_error(obj, event):
    errors.append(event)


out = []
for path in sys.argv[1:]:
    r = vtk.vtkXMLPolyDataReader()
    # The reader reports a malformed file (a piece without NumberOfPoints, ...) as an error
    # event and still returns an empty output: catch both.
    r.AddObserver("ErrorEvent", on_error)
    r.SetFileName(path)
    r.Update()
    if r.GetErrorCode() != 0 or errors:
        sys.exit(f"{path}: VTK reader error {r.GetErrorCode()} {errors}")
    d = r.GetOutput()
    pd = d.GetPointData()
    arrays = []
    for i in range(pd.GetNumberOfArrays()):
        a = pd.GetArray(i)
        rng = a.GetRange(-1) if a.GetNumberOfComponents() > 1 else a.GetRange(0)
        arrays.append({"name": a.GetName(), "components": a.GetNumberOfComponents(),
                       "tuples": a.GetNumberOfTuples(), "min": rng[0], "max": rng[1]})
    out.append({"file": path, "points": d.GetNumberOfPoints(), "verts": d.GetNumberOfVerts(),
                "polys": d.GetNumberOfPolys(), "bounds": list(d.GetBounds()), "arrays": arrays})
print(json.dumps(out))
