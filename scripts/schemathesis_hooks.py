"""Schemathesis hooks for scripts/schemathesis.sh: what openapi.yaml says that JSON Schema cannot.

- An `image` (a multipart part or a raw body) is a decodable JPEG, PNG or WebP, a photo of at least
  32x32 and, for an upload, a 2:1 panorama of at least 512x256. A schema can name the media type but
  cannot say what decodes, so the fuzzer is given real files: the demo panoramas named in
  $PANOLOC_FUZZ_PANORAMAS (colon-separated), downscaled to 512x256, in each of the three formats.
- A localize request's query fields are for raw bodies: with a form, the form's fields are the
  request's, so a generated form request is sent without them. (The server reads them beside a
  form too, as defaults the form's fields override, unchecked where overridden; openapi.yaml says
  "for raw bodies", and OpenAPI cannot tie a parameter to one media type.)
- `bbox`'s minimum is at most its maximum on each axis: its pattern bounds each number, but no
  schema keyword compares two of them, so a generated box with a minimum past its maximum has the
  two swapped. A box that breaks the pattern (negative tests) is left as it is.
"""

import io
import os

import schemathesis
from hypothesis import strategies as st
from PIL import Image

FORMATS = {"image/jpeg": "JPEG", "image/png": "PNG", "image/webp": "WEBP"}
SIZE = (512, 256)


def _encoded(paths):
    out = {media_type: [] for media_type in FORMATS}
    for path in paths:
        with Image.open(path) as image:
            small = image.convert("RGB").resize(SIZE, Image.Resampling.BILINEAR)
        for media_type, name in FORMATS.items():
            buf = io.BytesIO()
            small.save(buf, format=name, **({} if name == "PNG" else {"quality": 85}))
            out[media_type].append(buf.getvalue())
    return out


_paths = [p for p in os.environ.get("PANOLOC_FUZZ_PANORAMAS", "").split(":") if p]
if not _paths:
    raise SystemExit("schemathesis_hooks.py: set PANOLOC_FUZZ_PANORAMAS to demo panoramas (a.jpg:b.jpg)")
for _media_type, _files in _encoded(_paths).items():
    schemathesis.openapi.media_type(_media_type, st.sampled_from(_files))


def _ordered(bbox):
    try:
        values = [float(v) for v in bbox.split(",")]
    except (AttributeError, ValueError):
        return bbox
    if len(values) != 4:
        return bbox
    parts = bbox.split(",")
    for low, high in ((0, 2), (1, 3)):
        if values[low] > values[high]:
            parts[low], parts[high] = parts[high], parts[low]
    return ",".join(parts)


@schemathesis.hook
def map_query(context, query):
    operation = context.operation
    if operation is not None and operation.path == "/v1/panoramas" and query and "bbox" in query:
        query["bbox"] = _ordered(query["bbox"])
    return query


@schemathesis.hook
def before_call(context, case, kwargs):
    # Edits here are re-validated: a case left valid without the query is judged as one.
    if case.operation.path == "/v1/localize" and case.media_type == "multipart/form-data" and case.query:
        for name in ("top_n", "lat", "lon", "radius_m"):
            case.query.pop(name, None)


# schemathesis 4.32.5's coverage phase builds a form with a custom-encoded part (the image) from
# that part's strategy and fills every other required field with "": a case it calls valid that
# is not (lat "" is no number). A bounded number gets the middle of its range instead.
from schemathesis.specs.openapi.coverage import _operation as _coverage  # noqa: E402

_form_template = _coverage._generate_multipart_body_from_custom_strategies


def _form_template_with_numbers(body):
    template = _form_template(body)
    if template is not None:
        fields, part_types = template
        for name, schema in body.form_properties.items():
            bounded = schema.get("type") == "number" and {"minimum", "maximum"} <= schema.keys()
            if fields.get(name) == "" and name not in part_types and bounded:
                fields[name] = (schema["minimum"] + schema["maximum"]) / 2
    return template


_coverage._generate_multipart_body_from_custom_strategies = _form_template_with_numbers
