openapi: 3.1.0
info:
  title: panoloc
  version: 0.1.0
  description: >
    Visual place recognition against geotagged 360° panoramas (PanoVPR). POST a photo to /v1/localize and
    get the panoramas that show the same place, each with its best-matching window, the yaw of the photo in
    the panorama and, where the panorama's heading is known, the compass heading the photo looks along.
    Every error is a JSON `Error` object with a stable `code`, including those the HTTP layer makes itself
    on any route: 400 `bad_request` (a malformed request line or header, a path id that is not UTF-8),
    414 `uri_too_long`, 431 `headers_too_large` (over 100 headers, or a request head over about 128 KiB), 408 `body_timeout` (a body
    that did not arrive within the body read timeout), 408 `body_too_slow` (a body that, after a 5 s grace,
    arrives slower than the minimum body rate), 503 `overloaded` with Retry-After (the bodies arriving at
    once would pass the server's body memory budget), each closing the connection, and 503
    `too_many_connections` with Retry-After (past the connection limit, when no connection waiting on its
    client is old enough to be evicted for the newcomer; the connection is closed). An evicted connection
    is closed without an answer, as is a reader that takes a response slower than the minimum send rate.
    A connection whose request head is not complete within the header read timeout, or that stays
    idle past the idle timeout, is closed without an answer. `tests/api.rs` checks that the routes below
    are exactly the routes the server answers and that every example validates against its schema.
  license:
    name: MIT OR Apache-2.0
servers:
  - url: http://127.0.0.1:8080
paths:
  /:
    get:
      summary: The web page (upload a photo, see the matches).
      operationId: webPage
      responses:
        "200":
          description: HTML page.
          content:
            text/html:
              schema: {type: string}
  /app.js:
    get:
      summary: The web page's script.
      operationId: webScript
      responses:
        "200":
          description: JavaScript.
          content:
            text/javascript:
              schema: {type: string}
  /style.css:
    get:
      summary: The web page's style sheet.
      operationId: webStyle
      responses:
        "200":
          description: CSS.
          content:
            text/css:
              schema: {type: string}
  /healthz:
    get:
      summary: Liveness. The process answers; says nothing about the gallery.
      operationId: healthz
      responses:
        "200":
          description: Alive.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Health"}
              example: {status: ok}
  /readyz:
    get:
      summary: Readiness. Ready once the gallery and the encoder are loaded and the store answers (503 store_unavailable while a PostgreSQL gallery's database cannot be reached).
      operationId: readyz
      responses:
        "200":
          description: Ready.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Ready"}
              example: {status: ready, panoramas: 5, windows: 80, encoder: mobilenetv2/mean/224x224+crop/bilinear, ingest: ready}
        "503": {$ref: "#/components/responses/NotReady"}
  /metrics:
    get:
      summary: Prometheus metrics.
      description: >
        `panoloc_http_request_duration_seconds` (histogram by `route` and `status`),
        `panoloc_encode_queue_depth`, `panoloc_encode_queue_capacity`, `panoloc_encode_service_seconds`,
        `panoloc_encode_wait_budget_seconds`, `panoloc_gallery_panoramas`,
        `panoloc_gallery_windows`, `panoloc_gallery_segments`, `panoloc_indexing_backlog`, `panoloc_ready`.
      operationId: metrics
      responses:
        "200":
          description: Prometheus text exposition format 0.0.4.
          content:
            text/plain:
              schema: {type: string}
  /v1/localize:
    post:
      summary: Localize a photo.
      description: >
        Send `multipart/form-data` with an `image` part (JPEG, PNG or WebP) and optional text fields, or a
        raw `image/jpeg`, `image/png` or `image/webp` body with the same fields in the query string. The
        image's EXIF orientation is applied, and `photo` reports it with the focal length. HEIC/HEIF
        (declared or recognised by its bytes) is answered 415 with how to convert it. A GPS prior (`lat`, `lon` and `radius_m`, all three) restricts the search to
        panoramas within the radius and scores all of them exactly.
      operationId: localize
      parameters:
        - name: fields
          in: query
          required: false
          description: "For raw bodies: the form's fields as query parameters (`?top_n=3&lat=48.85&lon=2.29&radius_m=500`). The GPS prior is all three of `lat`, `lon` and `radius_m` or none (400 invalid_field otherwise)."
          style: form
          explode: true
          schema: {$ref: "#/components/schemas/LocalizeFields"}
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              type: object
              description: Other parts are ignored, but for a part whose name has control characters (400 invalid_multipart).
              required: [image]
              properties:
                image: {type: string, contentMediaType: image/jpeg, description: "The photo (JPEG, PNG or WebP; a file part under another name is answered 400 missing_image)."}
                top_n: {$ref: "#/components/schemas/LocalizeFields/properties/top_n"}
                lat: {$ref: "#/components/schemas/LocalizeFields/properties/lat"}
                lon: {$ref: "#/components/schemas/LocalizeFields/properties/lon"}
                radius_m: {$ref: "#/components/schemas/LocalizeFields/properties/radius_m"}
              dependentRequired: {lat: [lon, radius_m], lon: [lat, radius_m], radius_m: [lat, lon]}
              additionalProperties: false
            encoding:
              image: {contentType: "image/jpeg, image/png, image/webp"}
          image/jpeg:
            schema: {type: string, contentMediaType: image/jpeg}
          image/png:
            schema: {type: string, contentMediaType: image/png}
          image/webp:
            schema: {type: string, contentMediaType: image/webp}
      responses:
        "200":
          description: The best panoramas, best first.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/LocalizeResponse"}
              example:
                results:
                  - rank: 1
                    panorama_id: 3
                    external_id: pano_0004
                    lat: 48.8583
                    lon: 2.2945
                    score: 0.83
                    inliers: null
                    rank_score: 0.83
                    confidence: 0.97
                    yaw_deg: 131.2
                    window: {index: 5, yaw_deg: 127.5, fov_deg: 60.0, pitch_deg: 0.0, heading_deg: 311.2, bbox: {x: 1109, y: 341, width: 422, height: 342}}
                  - rank: 2
                    panorama_id: 9
                    external_id: null
                    lat: null
                    lon: null
                    score: 0.61
                    inliers: null
                    rank_score: 0.61
                    confidence: null
                    yaw_deg: 350.0
                    window: {index: 15, yaw_deg: 352.5, fov_deg: 60.0, pitch_deg: 0.0, heading_deg: null, bbox: {x: 1900, y: 341, width: 422, height: 342}}
                photo: {width: 4000, height: 3000, orientation: 1, focal_length_mm: 5.4, focal_length_35mm: 26.0, horizontal_fov_deg: 67.3}
                timing_ms: {decode: 3.1, encode: 9.8, search: 1.2, rerank: 0.0, total: 14.1}
                encoder: mobilenetv2/mean/224x224+crop/bilinear
        "400": {$ref: "#/components/responses/BadRequest"}
        "408": {$ref: "#/components/responses/BodyTimeout"}
        "413": {$ref: "#/components/responses/TooLarge"}
        "415": {$ref: "#/components/responses/UnsupportedMediaType"}
        "429": {$ref: "#/components/responses/RateLimited"}
        "500": {$ref: "#/components/responses/Internal"}
        "503": {$ref: "#/components/responses/Unavailable"}
  /v1/panoramas:
    get:
      summary: List searchable panoramas, optionally inside a bounding box.
      operationId: listPanoramas
      parameters:
        - {name: bbox, in: query, required: false, description: "minlon,minlat,maxlon,maxlat in degrees: longitudes in [-180, 180], latitudes in [-90, 90], each minimum at most its maximum, else 400 invalid_field. The pattern bounds each number, written as a plain decimal (the server reads exponents too); no schema keyword can compare the minimum with the maximum.", schema: {type: string, pattern: "^[-+]?0*(180(\\.0*)?|(1[0-7][0-9]|[0-9]{1,2})(\\.[0-9]*)?|\\.[0-9]+),[-+]?0*(90(\\.0*)?|[0-8]?[0-9](\\.[0-9]*)?|\\.[0-9]+),[-+]?0*(180(\\.0*)?|(1[0-7][0-9]|[0-9]{1,2})(\\.[0-9]*)?|\\.[0-9]+),[-+]?0*(90(\\.0*)?|[0-8]?[0-9](\\.[0-9]*)?|\\.[0-9]+)$", example: "2.29,48.85,2.30,48.86"}}
        - {name: limit, in: query, required: false, schema: {type: integer, minimum: 1, maximum: 1000, default: 100}}
      responses:
        "200":
          description: Panoramas in id order.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/PanoramaList"}
              example:
                panoramas:
                  - {id: 3, external_id: pano_0004, lat: 48.8583, lon: 2.2945, heading_deg: 90.0, captured_at: "2024-05-01T10:00:00Z", width: 2048, height: 1024, window_count: 16, image_url: /v1/panoramas/3/image, created_at: "2026-12-13T19:00:00.000Z"}
                truncated: false
        "400": {$ref: "#/components/responses/BadRequest"}
        "503": {$ref: "#/components/responses/Unavailable"}
  /v1/panoramas/{id}:
    get:
      summary: A searchable panorama's metadata.
      operationId: getPanorama
      parameters:
        - {$ref: "#/components/parameters/PanoramaId"}
      responses:
        "200":
          description: The panorama.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Panorama"}
              example: {id: 3, external_id: null, lat: 48.8583, lon: 2.2945, heading_deg: null, captured_at: null, width: 2048, height: 1024, window_count: 16, image_url: /v1/panoramas/3/image, created_at: "2026-12-13T19:00:00.000Z"}
          links:
            GetPanoramaImage: {operationId: getPanoramaImage, parameters: {id: "$response.body#/id"}}
            DeletePanorama: {operationId: deletePanorama, parameters: {id: "$response.body#/id"}}
        "400": {$ref: "#/components/responses/BadRequest"}
        "404": {$ref: "#/components/responses/NotFound"}
        "503": {$ref: "#/components/responses/Unavailable"}
  /v1/panoramas/{id}/image:
    get:
      summary: The stored panorama image, downscaled, or one window's rendered view.
      description: >
        Without parameters, the image exactly as ingested (JPEG, PNG or WebP), streamed from the store.
        `max_width` gives a JPEG no wider than that: a width the panorama fits gives the stored image, a smaller
        one is rounded down to one of 16, 24, 32, 48, 64, 96, 128, 192, 256, 384, 512, 768, 1024, 1536, 2048,
        3072, 4096, 6144, 8192. `window` gives window K's view as the encoder saw it (a JPEG). Answers are
        `Cache-Control: private, max-age=300` with a strong `ETag` (the image's sha256 and the rendition), and
        `If-None-Match` with it answers 304. Renders (thumbnails, window views) are cached and run on a pool of
        their own: when it is full the answer is 503 `overloaded` with `Retry-After`. A panorama whose image is
        no longer stored (purged by the writer beside a read-only server) is 404.
      operationId: getPanoramaImage
      parameters:
        - {$ref: "#/components/parameters/PanoramaId"}
        - {name: window, in: query, required: false, description: "A window index (0 to 2^32 - 1, else 400 invalid_field); one the panorama does not have is 404.", schema: {type: integer, minimum: 0, maximum: 4294967295}}
        - {name: max_width, in: query, required: false, schema: {type: integer, minimum: 16, maximum: 8192}}
        - {name: If-None-Match, in: header, required: false, schema: {type: string}, description: "An ETag this route gave (or a list, or `*`): 304 when it names this rendition."}
      responses:
        "200":
          description: The image.
          headers:
            ETag: {schema: {type: string}, description: "Strong: the image's sha256 and the rendition, quoted."}
            Cache-Control: {schema: {type: string}, description: "`private, max-age=300`."}
          content:
            image/jpeg:
              schema: {type: string, contentMediaType: image/jpeg}
            image/png:
              schema: {type: string, contentMediaType: image/png}
            image/webp:
              schema: {type: string, contentMediaType: image/webp}
        "304":
          description: Not modified (`If-None-Match` named this rendition's ETag); no body.
          headers:
            ETag: {schema: {type: string}}
            Cache-Control: {schema: {type: string}}
        "400": {$ref: "#/components/responses/BadRequest"}
        "404": {$ref: "#/components/responses/NotFound"}
        "500": {$ref: "#/components/responses/Internal"}
        "503": {$ref: "#/components/responses/Unavailable"}
  /v1/admin/panoramas:
    post:
      summary: Ingest a panorama (admin).
      description: >
        The upload is decoded and checked (an equirectangular 2:1 image within the pixel limit), stored
        durably with its job, and acknowledged with 202; indexing follows in the background. `?wait=true`
        waits for indexing (up to most of the request timeout; still queued after that is a 202). Posting an
        image that is already indexed, or queued with the same fields (a retry), returns its existing job;
        posting one that is queued with other fields is a 409 `conflict` naming its job (the queued fields
        would be lost otherwise: wait for the job, or delete its panorama and post again).
      operationId: ingestPanorama
      security: [{adminToken: []}]
      parameters:
        - {name: wait, in: query, required: false, description: "`true` or `1` waits for indexing; any other value (`false`), or none, does not: other values are not refused.", schema: {type: string, default: "false", example: "true"}}
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              type: object
              description: Other parts are ignored, but for a part whose name has control characters (400 invalid_multipart).
              required: [image, lat, lon]
              properties:
                image: {type: string, contentMediaType: image/jpeg, description: "An equirectangular panorama (JPEG, PNG or WebP): a full 360° x 180° one, 2:1, or a partial one that declares its coverage below."}
                lat: {type: number, minimum: -90, maximum: 90}
                lon: {type: number, minimum: -180, maximum: 180}
                heading_deg: {type: number, description: Compass bearing of the centre column (yaw 180°).}
                captured_at: {type: string, pattern: "^(|[0-9]{4}|[0-9]{4}-(0[1-9]|1[0-2])|([0-9]{4}-((0[13578]|1[02])-(0[1-9]|[12][0-9]|3[01])|(0[469]|11)-(0[1-9]|[12][0-9]|30)|02-(0[1-9]|1[0-9]|2[0-8]))|([0-9]{2}(0[48]|[2468][048]|[13579][26])|([02468][048]|[13579][26])00)-02-29)([Tt ]([01][0-9]|2[0-3]):[0-5][0-9]:([0-5][0-9]|60)(\\.[0-9]+)?[ \\t]*([Zz]|[+-]([01][0-9]|2[0-3]):?[0-5][0-9])?)?|([0-9]{4}:((0[13578]|1[02]):(0[1-9]|[12][0-9]|3[01])|(0[469]|11):(0[1-9]|[12][0-9]|30)|02:(0[1-9]|1[0-9]|2[0-8]))|([0-9]{2}(0[48]|[2468][048]|[13579][26])|([02468][048]|[13579][26])00):02:29)[Tt ]([01][0-9]|2[0-3]):[0-5][0-9]:([0-5][0-9]|60)(\\.[0-9]+)?[ \\t]*([Zz]|[+-]([01][0-9]|2[0-3]):?[0-5][0-9])?)$", description: "RFC 3339 (2021-07-29T11:16:42Z), EXIF (2021:07:29 11:16:42), a date (2021-07-29), a month (2021-07) or a year; stored as ISO 8601 (YYYY-MM-DD[THH:MM:SS[.fff][Z|±HH:MM]]) at the precision given. The pattern is the server's check (real days, leap years included); surrounding whitespace is trimmed and an empty value is no date. Anything else is 400 invalid_field."}
                external_id: {type: string}
                h_coverage_deg: {type: number, minimum: 90, maximum: 360, description: "For a partial panorama, with v_coverage_deg: the degrees of yaw the image spans from its left edge (column 0 is yaw 0). Both or neither; without them the image must be 2:1 (400 invalid_panorama otherwise). Windows are planned only where they fit (360 wraps at the seam); heading_deg is then the bearing of the centre column, yaw h_coverage_deg / 2. Out of (0, 360] or alone: 400 invalid_field; narrower than the widest window of the gallery's plan (90° for the default plan, whose banks are 45°, 60° and 90° wide): 400 invalid_panorama."}
                v_coverage_deg: {type: number, exclusiveMinimum: 0, maximum: 180, description: "For a partial panorama, with h_coverage_deg: the degrees of latitude the image spans, centred on the horizon."}
              dependentRequired: {h_coverage_deg: [v_coverage_deg], v_coverage_deg: [h_coverage_deg]}
              additionalProperties: false
            encoding:
              image: {contentType: "image/jpeg, image/png, image/webp"}
      responses:
        "200":
          description: Already indexed (a repeat of an earlier upload, or `wait=true` and done).
          headers:
            Location: {schema: {type: string}, description: The job URL.}
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Job"}
              example: {job_id: 1, panorama_id: 6, state: done, error: null, image_sha256: 9f2c5b1e0d8a7c6b5a4f3e2d1c0b9a8f7e6d5c4b3a2f1e0d9c8b7a6f5e4d3c2b, job_url: /v1/admin/jobs/1, panorama_url: /v1/panoramas/6, created_at: "2026-12-13T19:00:00.000Z", updated_at: "2026-12-13T19:00:01.000Z"}
          links:
            GetJob: {$ref: "#/components/links/GetJob"}
            GetPanorama: {$ref: "#/components/links/GetUploadedPanorama"}
            DeletePanorama: {$ref: "#/components/links/DeleteUploadedPanorama"}
        "202":
          description: Stored; indexing in the background.
          headers:
            Location: {schema: {type: string}, description: The job URL.}
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Job"}
              example: {job_id: 1, panorama_id: 6, state: queued, error: null, image_sha256: 9f2c5b1e0d8a7c6b5a4f3e2d1c0b9a8f7e6d5c4b3a2f1e0d9c8b7a6f5e4d3c2b, job_url: /v1/admin/jobs/1, panorama_url: /v1/panoramas/6, created_at: "2026-12-13T19:00:00.000Z", updated_at: "2026-12-13T19:00:00.000Z"}
          links:
            GetJob: {$ref: "#/components/links/GetJob"}
            GetPanorama: {$ref: "#/components/links/GetUploadedPanorama"}
            DeletePanorama: {$ref: "#/components/links/DeleteUploadedPanorama"}
        "400": {$ref: "#/components/responses/BadRequest"}
        "401": {$ref: "#/components/responses/Unauthorized"}
        "403": {$ref: "#/components/responses/Forbidden"}
        "408": {$ref: "#/components/responses/BodyTimeout"}
        "409": {$ref: "#/components/responses/Conflict"}
        "413": {$ref: "#/components/responses/TooLarge"}
        "415": {$ref: "#/components/responses/UnsupportedMediaType"}
        "422":
          description: "`wait=true` and indexing failed; the job says why."
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Job"}
        "500": {$ref: "#/components/responses/Internal"}
        "503": {$ref: "#/components/responses/Unavailable"}
        "507": {$ref: "#/components/responses/InsufficientStorage"}
  /v1/admin/panoramas/{id}:
    delete:
      summary: Delete a panorama (admin).
      description: A searchable panorama leaves search at once (a tombstone until compaction); one still queued, or being indexed, is cancelled and never becomes searchable, even across a crash.
      operationId: deletePanorama
      security: [{adminToken: []}]
      parameters:
        - {$ref: "#/components/parameters/PanoramaId"}
      responses:
        "200":
          description: Deleted.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Deleted"}
              example: {panorama_id: 6, deleted: true}
          links:
            GetPanorama: {operationId: getPanorama, parameters: {id: "$response.body#/panorama_id"}, description: A deleted panorama is 404.}
        "400": {$ref: "#/components/responses/BadRequest"}
        "401": {$ref: "#/components/responses/Unauthorized"}
        "403": {$ref: "#/components/responses/Forbidden"}
        "404": {$ref: "#/components/responses/NotFound"}
        "503": {$ref: "#/components/responses/Unavailable"}
  /v1/admin/jobs/{id}:
    get:
      summary: An ingest job (admin).
      operationId: getJob
      security: [{adminToken: []}]
      parameters:
        - {name: id, in: path, required: true, description: A 64-bit id (another is 400 invalid_id)., schema: {type: integer, format: int64, minimum: -9223372036854775808, maximum: 9223372036854775807}}
      responses:
        "200":
          description: The job.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Job"}
              example: {job_id: 2, panorama_id: 7, state: failed, error: "decoding image: ...", image_sha256: 0b9a8f7e6d5c4b3a2f1e0d9c8b7a6f5e4d3c2b9f2c5b1e0d8a7c6b5a4f3e2d1c, job_url: /v1/admin/jobs/2, panorama_url: /v1/panoramas/7, created_at: "2026-12-13T19:00:00.000Z", updated_at: "2026-12-13T19:00:01.000Z"}
          links:
            GetPanorama: {operationId: getPanorama, parameters: {id: "$response.body#/panorama_id"}}
        "400": {$ref: "#/components/responses/BadRequest"}
        "401": {$ref: "#/components/responses/Unauthorized"}
        "403": {$ref: "#/components/responses/Forbidden"}
        "404": {$ref: "#/components/responses/NotFound"}
        "503": {$ref: "#/components/responses/Unavailable"}
components:
  links:
    GetJob: {operationId: getJob, parameters: {id: "$response.body#/job_id"}, description: The upload's job.}
    GetUploadedPanorama: {operationId: getPanorama, parameters: {id: "$response.body#/panorama_id"}, description: The uploaded panorama (404 until its job is done).}
    DeleteUploadedPanorama: {operationId: deletePanorama, parameters: {id: "$response.body#/panorama_id"}, description: "Deletes the uploaded panorama, or cancels its job."}
  securitySchemes:
    adminToken:
      type: http
      scheme: bearer
      description: The server's PANOLOC_ADMIN_TOKEN. Without one configured, admin routes answer 403.
  parameters:
    PanoramaId:
      name: id
      in: path
      required: true
      description: A 64-bit id (another is 400 invalid_id; one that names no panorama is 404).
      schema: {type: integer, format: int64, minimum: -9223372036854775808, maximum: 9223372036854775807}
  responses:
    BadRequest:
      description: "Malformed input: invalid_image, image_too_small (a photo under 32x32, a panorama under 512x256), invalid_field, missing_field, missing_image, invalid_multipart, invalid_body, invalid_id, invalid_panorama, bad_request."
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
          example: {error: {code: invalid_image, message: "decoding image: unexpected end of file"}}
    Unauthorized:
      description: Missing or wrong bearer token.
      headers:
        WWW-Authenticate: {schema: {type: string, const: 'Bearer realm="panoloc"'}}
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
          example: {error: {code: unauthorized, message: a valid admin bearer token is required}}
    Forbidden:
      description: Admin routes are disabled (no token configured, or a read-only server).
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
          example: {error: {code: admin_disabled, message: "admin routes are disabled: start the server with PANOLOC_ADMIN_TOKEN (and not --read-only)"}}
    NotFound:
      description: No such panorama, window or job.
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
          example: {error: {code: not_found, message: no searchable panorama 42}}
    Conflict:
      description: The external id already belongs to another panorama, or the image is queued already with other fields (the message names its job).
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
          example: {error: {code: conflict, message: "external id \"pano_1\" already belongs to panorama 3"}}
    TooLarge:
      description: "The body is over the byte limit (payload_too_large; a declared Content-Length over it is refused before the body is read), or the image declares more pixels than allowed, or would decode to more bytes than its budget (4 a pixel of the pixel limit; 16-bit samples and alpha count, a PNG that is not interlaced is read into 3 a pixel) (image_too_large)."
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
          example: {error: {code: image_too_large, message: "image is 30000x30000, more than the limit of 50000000 pixels"}}
    UnsupportedMediaType:
      description: Neither multipart/form-data nor image/jpeg, image/png or image/webp; or a HEIC/HEIF image, which this build cannot decode.
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
          example: {error: {code: unsupported_media_type, message: "content type text/plain is not accepted; use multipart/form-data, image/jpeg, image/png or image/webp"}}
    Internal:
      description: A fault of the server; details are in its log.
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
          example: {error: {code: internal, message: internal error; see the server log}}
    NotReady:
      description: The gallery is still loading (not_ready), or, served over PostgreSQL, its database cannot be reached (store_unavailable).
      headers:
        Retry-After: {schema: {type: integer}}
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
          example: {error: {code: not_ready, message: the gallery is still loading}}
    Unavailable:
      description: "Overloaded (the encode queue is full, or a photo's expected wait is over the wait budget: overloaded, answered before the body is read), still loading (not_ready), too slow (timeout), or past the connection limit (too_many_connections), or, served over PostgreSQL, the database cannot be reached (store_unavailable). Retry after the Retry-After seconds."
      headers:
        Retry-After: {schema: {type: integer}}
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
          example: {error: {code: overloaded, message: the server is busy encoding other photos; retry shortly}}
    RateLimited:
      description: "This client (by IP) sent more than `--rate-limit-per-minute` (rate_limited; off by default). Retry after the Retry-After seconds."
      headers:
        Retry-After: {schema: {type: integer}}
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
          example: {error: {code: rate_limited, message: too many requests from this client; retry in 10 s}}
    BodyTimeout:
      description: "The body did not arrive within the body read timeout (body_timeout), or arrived slower than the minimum body rate after a grace (body_too_slow); the connection is closed."
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
          example: {error: {code: body_timeout, message: the request body did not arrive within 60 s}}
    InsufficientStorage:
      description: "The server's disk is full (insufficient_storage). Nothing was stored; retry after the Retry-After seconds."
      headers:
        Retry-After: {schema: {type: integer}}
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
          example: {error: {code: insufficient_storage, message: "the server's disk is full; nothing was stored, retry later"}}
  schemas:
    LocalizeFields:
      type: object
      description: "The search's fields: the form's text parts, or a raw body's query parameters. A GPS prior is all three of `lat`, `lon` and `radius_m`, or none."
      properties:
        top_n: {type: integer, minimum: 1, maximum: 50, default: 5, description: Results to return.}
        lat: {type: number, minimum: -90, maximum: 90, description: GPS prior latitude.}
        lon: {type: number, minimum: -180, maximum: 180, description: GPS prior longitude.}
        radius_m: {type: number, exclusiveMinimum: 0, maximum: 50000, description: "GPS prior radius in metres, at most 50 km."}
      dependentRequired: {lat: [lon, radius_m], lon: [lat, radius_m], radius_m: [lat, lon]}
    Error:
      type: object
      required: [error]
      additionalProperties: false
      properties:
        error:
          type: object
          required: [code, message]
          additionalProperties: false
          properties:
            code: {type: string}
            message: {type: string}
    Health:
      type: object
      required: [status]
      properties:
        status: {type: string, enum: [ok]}
    Ready:
      type: object
      required: [status, panoramas, windows, encoder, ingest]
      additionalProperties: false
      properties:
        status: {type: string, enum: [ready]}
        panoramas: {type: integer, minimum: 0}
        windows: {type: integer, minimum: 0}
        encoder: {type: string}
        ingest: {type: string, enum: [ready, disk_full, read_only], description: "disk_full: the last write of an upload or of the ingest worker met a full disk and none has succeeded since; searches are served, uploads get 507 and queued jobs wait for space."}
    PixelBox:
      type: object
      description: In stored-panorama pixels. `x + width` may pass the right edge; the box then wraps to column 0.
      required: [x, y, width, height]
      additionalProperties: false
      properties:
        x: {type: integer, minimum: 0}
        y: {type: integer, minimum: 0}
        width: {type: integer, minimum: 1}
        height: {type: integer, minimum: 1}
    Window:
      type: object
      required: [index, yaw_deg, fov_deg, pitch_deg, heading_deg, bbox]
      additionalProperties: false
      properties:
        index: {type: integer, minimum: 0, description: "bank * N + i for the i-th window of its bank's ring of N (one bank: 0..N)."}
        yaw_deg: {type: number, minimum: 0, maximum: 360, description: The window's centre yaw from the panorama's left edge.}
        fov_deg: {type: number}
        pitch_deg: {type: number, minimum: -60, maximum: 60, description: "Tilt of the window's view above the horizon, degrees."}
        heading_deg: {type: [number, "null"], minimum: 0, maximum: 360, description: "Compass bearing the photo looks along: the panorama's heading + (yaw - 180) mod 360, from the refined yaw. Null when the panorama's heading is unknown."}
        bbox: {$ref: "#/components/schemas/PixelBox"}
    LocalizeResult:
      type: object
      required: [rank, panorama_id, external_id, lat, lon, score, inliers, rank_score, confidence, yaw_deg, window]
      additionalProperties: false
      properties:
        rank: {type: integer, minimum: 1}
        panorama_id: {type: integer}
        external_id: {type: [string, "null"]}
        lat: {type: [number, "null"]}
        lon: {type: [number, "null"]}
        score: {type: number, minimum: -1, maximum: 1, description: Cosine similarity of the photo and the best window.}
        inliers: {type: [integer, "null"], minimum: 0, description: "Patch matches of the photo and the best window that one homography explains, when the server re-ranks by local matches (serve --rerank K) and the gallery stores local features; null otherwise."}
        rank_score: {type: number, description: "What the order follows: score, plus the weighted share of the photo's patches verified when re-ranked."}
        confidence: {type: [number, "null"], minimum: 0, maximum: 1, description: "Calibrated probability that this panorama is within 25 m of the photo's place (Platt scaling fitted on held-out queries; see docs/RESULTS.md). Null when no calibration fits the gallery's encoder and window plan."}
        yaw_deg: {type: number, minimum: 0, maximum: 360, description: "The photo's centre yaw in the panorama, refined between the best window's neighbours."}
        window: {$ref: "#/components/schemas/Window"}
    Timing:
      type: object
      required: [decode, encode, search, rerank, total]
      additionalProperties: false
      properties:
        decode: {type: number, minimum: 0}
        encode: {type: number, minimum: 0}
        search: {type: number, minimum: 0}
        rerank: {type: number, minimum: 0, description: Re-ranking by local matches; 0 when off.}
        total: {type: number, minimum: 0}
    LocalizeResponse:
      type: object
      required: [results, photo, timing_ms, encoder]
      additionalProperties: false
      properties:
        results: {type: array, items: {$ref: "#/components/schemas/LocalizeResult"}}
        photo: {$ref: "#/components/schemas/Photo"}
        timing_ms: {$ref: "#/components/schemas/Timing"}
        encoder: {type: string}
    Photo:
      type: object
      description: The query photo as decoded (upright) and what its EXIF says of its lens; null where the EXIF is silent.
      required: [width, height, orientation, focal_length_mm, focal_length_35mm, horizontal_fov_deg]
      additionalProperties: false
      properties:
        width: {type: integer, minimum: 1, description: After the EXIF orientation.}
        height: {type: integer, minimum: 1}
        orientation: {type: [integer, "null"], minimum: 1, maximum: 8, description: EXIF orientation (1 upright); applied before encoding.}
        focal_length_mm: {type: [number, "null"], exclusiveMinimum: 0}
        focal_length_35mm: {type: [number, "null"], exclusiveMinimum: 0, description: EXIF FocalLengthIn35mmFilm.}
        horizontal_fov_deg: {type: [number, "null"], exclusiveMinimum: 0, maximum: 180, description: "Degrees across the upright photo's width, from the 35 mm equivalent focal length: compare with the window's fov_deg."}
    Panorama:
      type: object
      required: [id, external_id, lat, lon, heading_deg, captured_at, width, height, window_count, image_url, created_at]
      additionalProperties: false
      properties:
        id: {type: integer}
        external_id: {type: [string, "null"]}
        lat: {type: [number, "null"]}
        lon: {type: [number, "null"]}
        heading_deg: {type: [number, "null"]}
        captured_at: {type: [string, "null"]}
        width: {type: integer, minimum: 1}
        height: {type: integer, minimum: 1}
        window_count: {type: integer, minimum: 0}
        image_url: {type: string}
        created_at: {type: string}
    PanoramaList:
      type: object
      required: [panoramas, truncated]
      additionalProperties: false
      properties:
        panoramas: {type: array, items: {$ref: "#/components/schemas/Panorama"}}
        truncated: {type: boolean}
    Job:
      type: object
      required: [job_id, panorama_id, state, error, image_sha256, job_url, panorama_url, created_at, updated_at]
      additionalProperties: false
      properties:
        job_id: {type: integer}
        panorama_id: {type: integer, description: Reserved at upload; the panorama has this id once indexed.}
        state: {type: string, enum: [queued, done, failed, cancelled]}
        error: {type: [string, "null"]}
        image_sha256: {type: string, pattern: "^[0-9a-f]{64}$"}
        job_url: {type: string}
        panorama_url: {type: string}
        created_at: {type: string}
        updated_at: {type: string}
    Deleted:
      type: object
      required: [panorama_id, deleted]
      additionalProperties: false
      properties:
        panorama_id: {type: integer}
        deleted: {type: boolean}
