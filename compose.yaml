# Index a folder of panoramas, then serve it:
#
#   mkdir -p panoramas && cp /path/to/*.jpg panoramas/    # EXIF GPS + GPano, or a manifest.csv
#   docker compose up --build
#
# `index` runs once and exits (a bad file is reported and skipped; the exit status is then 1 and
# `serve` does not start: fix or remove it and run again, indexed files are skipped); `serve`
# starts when it succeeded, on http://127.0.0.1:8080/. Both share the `gallery` volume, which
# starts owned by the image's user (uid 10001). Add panoramas later with
# `docker compose run --rm index`, or through the admin API with PANOLOC_ADMIN_TOKEN set.
services:
  index:
    build: .
    image: panoloc
    command: ["index", "/panoramas"]
    volumes:
      - ./panoramas:/panoramas:ro
      - gallery:/var/lib/panoloc/gallery
  serve:
    image: panoloc
    depends_on:
      index:
        condition: service_completed_successfully
    command: ["serve"]
    ports:
      - "127.0.0.1:8080:8080"
    environment:
      # Empty: the admin routes stay off. Set it (in the shell or .env) to enable them.
      PANOLOC_ADMIN_TOKEN: ${PANOLOC_ADMIN_TOKEN:-}
    volumes:
      - gallery:/var/lib/panoloc/gallery
    restart: unless-stopped
volumes:
  gallery: {}
