openapi: 3.0.3
info:
  title: Sublayer daemon API
  version: 0.1.0
  description: |
    HTTP API of the Sublayer live daemon (the Z anti-aliasing filter between the print host and
    the printer). It serves the dashboard at `/` and is what the OctoPrint plugin and scripts use.

    Security: the daemon binds 127.0.0.1 by default (config `api.bind`). Every request that
    changes state needs the token, sent as `X-Api-Key: <token>` or `Authorization: Bearer <token>`.
    Reads (`GET /api/*`, `/metrics`, the WebSocket) need it too unless `api.public_reads` is true.
    The dashboard page, its static assets and this document never need it. Browsers cannot set
    headers on a WebSocket, so `/api/events` also accepts the token as the `token` query parameter.

    Errors are JSON: `{"error": "<code>", "message": "<one line>"}` with a 4xx status.

    The API shares the daemon's event loop with the serial path. Under a flood of reads
    (status, metrics, config, dashboard files) those are answered one at a time and delayed
    once they take more than `api.max_share` of the loop's time: the printer comes first.
servers:
  - url: http://127.0.0.1:8765
security:
  - apiKey: []
  - bearer: []
paths:
  /:
    get:
      summary: The dashboard page (HTML, no external resources)
      security: []
      responses:
        "200":
          description: HTML page
          content:
            text/html:
              schema: {type: string}
  /static/{name}:
    get:
      summary: A dashboard asset (only files shipped in daemon/static/ are served)
      security: []
      parameters:
        - name: name
          in: path
          required: true
          schema: {type: string, pattern: "^[A-Za-z0-9_-][A-Za-z0-9._-]*$"}
      responses:
        "200":
          description: The asset
          content:
            text/css: {schema: {type: string}}
            application/javascript: {schema: {type: string}}
        "404": {$ref: "#/components/responses/Error"}
  /api/openapi.yaml:
    get:
      summary: This document
      security: []
      responses:
        "200":
          description: OpenAPI 3 description
          content:
            application/yaml:
              schema: {type: object}
  /api/status:
    get:
      summary: Connection states, job, temperatures, counters, last layer's engine statistics
      responses:
        "200":
          description: Daemon snapshot
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Status"}
        "401": {$ref: "#/components/responses/Error"}
        "403": {$ref: "#/components/responses/Error"}
  /api/mesh:
    put:
      summary: Upload the mesh of the part being printed (replaces the current mesh once validated)
      description: |
        The raw file is the request body (no multipart). The format is taken from the extension
        of `name`, else from the Content-Type. The name is reduced to its last path component and
        to `[A-Za-z0-9._-]`; the validated file is kept as `<api.state_dir>/meshes/<name>`.
        The current mesh is only replaced once the new one has been parsed and checked.
      parameters:
        - name: name
          in: query
          required: false
          description: File name, e.g. `part.stl`; only its extension and safe characters are used
          schema: {type: string, maxLength: 255}
        - name: transform
          in: query
          required: false
          description: "Placement of the mesh on the bed: auto (default; centred on the extrusion, bottom on the bed), none, 3mf, or an offset x,y,z in mm"
          schema: {type: string, maxLength: 200}
      requestBody:
        required: true
        content:
          application/octet-stream:
            schema: {type: string, format: binary}
          model/stl:
            schema: {type: string, format: binary}
          model/obj:
            schema: {type: string, format: binary}
          model/3mf:
            schema: {type: string, format: binary}
          application/ply:
            schema: {type: string, format: binary}
      responses:
        "200":
          description: Mesh accepted and in use
          content:
            application/json:
              schema: {$ref: "#/components/schemas/MeshInfo"}
        "400": {$ref: "#/components/responses/Error"}
        "401": {$ref: "#/components/responses/Error"}
        "403": {$ref: "#/components/responses/Error"}
        "413": {$ref: "#/components/responses/Error"}
        "415": {$ref: "#/components/responses/Error"}
        "422": {$ref: "#/components/responses/Error"}
    delete:
      summary: Stop anti-aliasing (layers pass through unmodified from the next layer on)
      responses:
        "200":
          description: Mesh cleared
          content:
            application/json:
              schema:
                type: object
                required: [mesh]
                properties:
                  mesh: {nullable: true, type: object}
        "401": {$ref: "#/components/responses/Error"}
        "403": {$ref: "#/components/responses/Error"}
  /api/job:
    post:
      summary: Cancel, pause, resume the job, or flush the layer buffer
      requestBody:
        required: true
        content:
          application/json:
            schema:
              type: object
              required: [action]
              properties:
                action:
                  type: string
                  enum: [cancel, pause, resume, flush]
      responses:
        "200":
          description: Action carried out; the daemon's answer
          content:
            application/json:
              schema: {type: object}
        "400": {$ref: "#/components/responses/Error"}
        "401": {$ref: "#/components/responses/Error"}
        "403": {$ref: "#/components/responses/Error"}
        "409": {$ref: "#/components/responses/Error"}
        "415": {$ref: "#/components/responses/Error"}
  /api/layers/{n}:
    get:
      summary: One recent layer's toolpaths before and after anti-aliasing, with per-vertex delta
      parameters:
        - name: n
          in: path
          required: true
          description: Layer index as counted by the daemon (0 = first layer of the job)
          schema: {type: integer, minimum: 0}
      responses:
        "200":
          description: The layer
          content:
            application/json:
              schema: {$ref: "#/components/schemas/LayerDetail"}
        "400": {$ref: "#/components/responses/Error"}
        "401": {$ref: "#/components/responses/Error"}
        "403": {$ref: "#/components/responses/Error"}
        "404": {$ref: "#/components/responses/Error"}
  /api/config:
    get:
      summary: The daemon's full configuration, secrets (api.token and any *token/*password/*secret key) removed
      responses:
        "200":
          description: Configuration
          content:
            application/json:
              schema: {type: object}
        "401": {$ref: "#/components/responses/Error"}
        "403": {$ref: "#/components/responses/Error"}
  /metrics:
    get:
      summary: Prometheus text exposition format (version 0.0.4)
      responses:
        "200":
          description: Metrics
          content:
            text/plain:
              schema: {type: string}
        "401": {$ref: "#/components/responses/Error"}
        "403": {$ref: "#/components/responses/Error"}
  /api/events:
    get:
      summary: WebSocket of live events
      description: |
        Upgrade to a WebSocket. Messages are JSON text frames:
        - `{"type": "hello", "time", "status": Status}` once on connect;
        - `{"type": "status", "time", "status": Status}` at most 4 per second (the daemon's
          status events are coalesced; one is also sent every second while a client is connected);
        - `{"type": "layer", "time", ...LayerStats}` when a layer has been processed or passed;
        - `{"type": "log", "time", "level", "message"}` for warnings and errors;
        - `{"type": "dropped", "count"}` if this client was too slow and lost events.
        Messages from the client are ignored.
      parameters:
        - name: token
          in: query
          required: false
          schema: {type: string}
      responses:
        "101": {description: Switching to the WebSocket protocol}
        "400": {$ref: "#/components/responses/Error"}
        "401": {$ref: "#/components/responses/Error"}
        "403": {$ref: "#/components/responses/Error"}
components:
  securitySchemes:
    apiKey:
      type: apiKey
      in: header
      name: X-Api-Key
    bearer:
      type: http
      scheme: bearer
  responses:
    Error:
      description: Error
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
  schemas:
    Error:
      type: object
      required: [error, message]
      properties:
        error: {type: string, description: "machine-readable code, e.g. too_large, unsupported_type, bad_mesh, unauthorized"}
        message: {type: string}
    MeshInfo:
      type: object
      description: What daemon.set_mesh returned (at least the stored name)
      required: [name]
      properties:
        name: {type: string}
        transform: {type: string}
        bytes: {type: integer}
        stored: {type: string, description: "where the file is kept, relative to api.state_dir"}
      additionalProperties: true
    Temperature:
      type: object
      properties:
        actual: {type: number, nullable: true}
        target: {type: number, nullable: true}
    LayerStats:
      type: object
      description: |
        Engine statistics of one layer (the daemon's `last_layer`, and the payload of "layer"
        events). Times are seconds. Unknown extra keys are allowed and shown as they are.
      properties:
        n: {type: integer, description: layer index}
        z: {type: number, description: "mm, the layer's nominal Z"}
        passed: {type: boolean, description: "true = sent unmodified"}
        reason: {type: string, nullable: true, description: "why it passed unmodified (no_mesh, late, outside_mesh, ...)"}
        processing_time: {type: number, description: "s, time the engine took for this layer"}
        print_time: {type: number, description: "s, the layer's estimated print time"}
        ordering_time: {type: number, description: "s, part of processing_time spent ordering paths"}
        vertices: {type: integer}
        vertices_displaced: {type: integer}
        max_abs_delta: {type: number, description: mm}
        seams: {type: integer}
        ploughs: {type: integer}
      additionalProperties: true
    Status:
      type: object
      required: [host, printer, job, counters]
      properties:
        host:
          type: object
          properties:
            connected: {type: boolean}
            link: {type: string, nullable: true}
        printer:
          type: object
          properties:
            connected: {type: boolean}
            port: {type: string, nullable: true}
            baudrate: {type: integer, nullable: true}
            state: {type: string}
            temperatures:
              type: object
              description: 'by sensor name as Marlin reports it (T0, T1, B, C), e.g. {"T0": {"actual": 210.2, "target": 210}}'
              additionalProperties: {$ref: "#/components/schemas/Temperature"}
        job:
          type: object
          properties:
            active: {type: boolean}
            paused: {type: boolean}
            mesh: {type: object, nullable: true, additionalProperties: true, description: "MeshInfo, or null without mesh"}
            transform: {type: string, nullable: true}
            layer: {type: integer, nullable: true, description: "index of the layer being printed"}
            layers_total: {type: integer, nullable: true}
            lines_received: {type: integer}
            lines_sent: {type: integer}
            lines_acked: {type: integer}
            buffer_lines: {type: integer}
            buffer_layers: {type: integer}
        counters:
          type: object
          properties:
            resends: {type: integer}
            errors: {type: integer}
            layers_processed: {type: integer}
            layers_passed: {type: integer}
            passed_reasons: {type: object, additionalProperties: {type: integer}}
            lines_per_s: {type: number}
        last_layer:
          nullable: true
          allOf: [{$ref: "#/components/schemas/LayerStats"}]
        log:
          type: array
          items:
            type: object
            properties:
              time: {type: number, description: unix time s}
              level: {type: string, enum: [debug, info, warning, error]}
              message: {type: string}
        api:
          type: object
          description: added by the API
          properties:
            ws_clients: {type: integer}
            events_dropped: {type: integer}
    LayerDetail:
      type: object
      description: |
        Paths are polylines of [x, y, z] vertices in mm, printer coordinates. `before` is the
        slicer's layer (extrusions only), `after` what is sent to the printer; `delta[i][j]`
        is the Z displacement in mm of vertex j of after[i] against the flat layer (0 where
        untouched). `roles[i]` is the slicer's ;TYPE: label of after[i] when known.
      required: [n, z, before, after, delta]
      properties:
        n: {type: integer}
        z: {type: number, description: "mm, nominal Z of the layer"}
        height: {type: number, description: "mm, layer height h"}
        passed: {type: boolean}
        before:
          type: array
          items:
            type: array
            items: {type: array, items: {type: number}, minItems: 3, maxItems: 3}
        after:
          type: array
          items:
            type: array
            items: {type: array, items: {type: number}, minItems: 3, maxItems: 3}
        delta:
          type: array
          items: {type: array, items: {type: number}}
        roles:
          type: array
          items: {type: string, nullable: true}
        stats: {$ref: "#/components/schemas/LayerStats"}
