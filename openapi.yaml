openapi: 3.1.0
info:
  title: panoloc
  version: 0.1.0
  description: >
    Visual place recognition against geotagged 360° panoramas. The HTTP service is not built yet: this
    document lists exactly the routes served, which today is none. The service issue adds /v1/localize,
    the admin ingest routes and the operations endpoints, together with a test that keeps this file and
    the router identical.
paths: {}
