openapi: 3.0.3
info:
  title: EffLoc relocalization service
  version: 0.1.0
  description: |
    One camera frame in, the camera's 6-DoF pose out, computed by EffLoc (a
    lightweight vision transformer) on ONNX Runtime with dynamic batching.
    Positions are metres in the scene's frame; orientations are unit quaternions,
    w first, on the w >= 0 hemisphere. Every error is JSON:
    `{"error": {"code": "...", "message": "..."}}`.

    Images: baseline, progressive and arithmetic-coded JPEGs (YCbCr, grey, CMYK,
    YCCK) and PNGs (RGB, RGBA, grey, grey+alpha, palette; 8 or 16 bits), converted to
    RGB as Pillow does, except that 16-bit PNGs are scaled to 8 bits (Pillow clips
    them). EXIF orientation is ignored, as the PyTorch reference does, unless the
    server runs with --exif-orientation apply.

    One server holds a repository of scene models (`--models DIR`, one ONNX file
    per scene, named by its `effloc.scene` metadata), reloaded while serving when a
    file is added, changed or removed. Each frame goes to its scene's model.
paths:
  /v1/scenes/{scene}/relocalize:
    post:
      summary: Relocalize one camera frame in a scene
      description: |
        The body is the encoded image (JPEG or PNG), or a multipart/form-data body
        whose field `image` holds it. The image is resized (shorter side), centre
        cropped and normalised exactly as the scene's model metadata says. The
        response names the model version that answered: while a new version of the
        scene's file is swapped in, each request runs wholly on the old or the new one.
        When the scene's model carries a map (`effloc map attach`), the regressed pose
        is refined against the scene's geometry (local features, PnP): `pose_source`
        says which pose answered, `refinement` what the refinement found.
      operationId: relocalizeInScene
      parameters:
        - {$ref: "#/components/parameters/Scene"}
        - {$ref: "#/components/parameters/Refine"}
        - {$ref: "#/components/parameters/Intrinsics"}
      security: [{}, {apiToken: []}]
      requestBody: {$ref: "#/components/requestBodies/Image"}
      responses:
        "200": {$ref: "#/components/responses/Relocalized"}
        "400": {$ref: "#/components/responses/BadImage"}
        "401": {$ref: "#/components/responses/Unauthorized"}
        "404": {$ref: "#/components/responses/NoSuchScene"}
        "408": {$ref: "#/components/responses/BodyTimeout"}
        "413": {$ref: "#/components/responses/BodyTooLarge"}
        "415": {$ref: "#/components/responses/UnsupportedMediaType"}
        "422": {$ref: "#/components/responses/ImageUnprocessable"}
        "500": {$ref: "#/components/responses/InferenceFailed"}
        "429": {$ref: "#/components/responses/TooManyUploads"}
        "503": {$ref: "#/components/responses/Unavailable"}
  /v1/relocalize:
    post:
      summary: Relocalize one camera frame in the default scene
      description: |
        As /v1/scenes/{scene}/relocalize, in the default scene (--default-scene, or
        the only scene loaded). With several scenes and no default: 404
        no_default_scene.
      operationId: relocalize
      parameters:
        - {$ref: "#/components/parameters/Refine"}
        - {$ref: "#/components/parameters/Intrinsics"}
      security: [{}, {apiToken: []}]
      requestBody: {$ref: "#/components/requestBodies/Image"}
      responses:
        "200": {$ref: "#/components/responses/Relocalized"}
        "400": {$ref: "#/components/responses/BadImage"}
        "401": {$ref: "#/components/responses/Unauthorized"}
        "404": {$ref: "#/components/responses/NoSuchScene"}
        "408": {$ref: "#/components/responses/BodyTimeout"}
        "413": {$ref: "#/components/responses/BodyTooLarge"}
        "415": {$ref: "#/components/responses/UnsupportedMediaType"}
        "422": {$ref: "#/components/responses/ImageUnprocessable"}
        "500": {$ref: "#/components/responses/InferenceFailed"}
        "429": {$ref: "#/components/responses/TooManyUploads"}
        "503": {$ref: "#/components/responses/Unavailable"}
  /relocalize:
    post:
      summary: Relocalize one camera frame in the default scene (the path fleet backends are told to call)
      operationId: relocalizePlain
      parameters:
        - {$ref: "#/components/parameters/Refine"}
        - {$ref: "#/components/parameters/Intrinsics"}
      security: [{}, {apiToken: []}]
      requestBody: {$ref: "#/components/requestBodies/Image"}
      responses:
        "200": {$ref: "#/components/responses/Relocalized"}
        "400": {$ref: "#/components/responses/BadImage"}
        "401": {$ref: "#/components/responses/Unauthorized"}
        "404": {$ref: "#/components/responses/NoSuchScene"}
        "408": {$ref: "#/components/responses/BodyTimeout"}
        "413": {$ref: "#/components/responses/BodyTooLarge"}
        "415": {$ref: "#/components/responses/UnsupportedMediaType"}
        "422": {$ref: "#/components/responses/ImageUnprocessable"}
        "500": {$ref: "#/components/responses/InferenceFailed"}
        "429": {$ref: "#/components/responses/TooManyUploads"}
        "503": {$ref: "#/components/responses/Unavailable"}
  /v1/models:
    get:
      summary: Every scene of the model repository, with its state, version and model
      description: |
        The public port lists each scene's name, state and version and what a client needs
        to send it frames (the model's identity, input and preprocessing). The operator's
        fields (model file, load error, memory, metadata, scene index, output layout,
        translation statistics) are listed only by the admin listener's /v1/models
        (--admin-addr, behind --admin-token-file's token), or, without --admin-addr, to a
        request on the public port that carries the admin token.
      operationId: listModels
      security: [{}, {apiToken: []}]
      responses:
        "401": {$ref: "#/components/responses/Unauthorized"}
        "200":
          description: The scenes
          content:
            application/json:
              schema:
                type: object
                required: [default_scene, models]
                properties:
                  default_scene: {type: string, nullable: true, description: "the scene of /v1/relocalize; null: none"}
                  models:
                    type: array
                    items: {$ref: "#/components/schemas/SceneStatus"}
  /v1/models/{scene}/reload:
    post:
      summary: Load the scene's model file again now (admin; on --admin-addr instead when it is given)
      description: |
        Reads the scene's file; if its bytes changed, the new version is loaded,
        checked and warmed up off the serving path, then swapped in (requests already
        admitted finish on the version they started with). A file that fails to load
        leaves the previous version serving (422). Needs the bearer token of
        --admin-token-file; without that flag the route answers 403.
      operationId: reloadModel
      security:
        - adminToken: []
      parameters:
        - {$ref: "#/components/parameters/Scene"}
      responses:
        "200":
          description: Reloaded (or unchanged)
          content:
            application/json:
              schema: {$ref: "#/components/schemas/ReloadOutcome"}
        "401":
          description: "Missing or wrong bearer token (unauthorized)"
          headers:
            WWW-Authenticate:
              schema: {type: string}
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Error"}
        "403":
          description: "Admin routes disabled: no --admin-token-file (admin_disabled)"
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Error"}
        "404": {$ref: "#/components/responses/NoSuchScene"}
        "422":
          description: "The file failed to load; the previous version keeps serving (reload_failed)"
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Error"}
  /livez:
    get:
      summary: Liveness (the process answers)
      operationId: livez
      responses:
        "200":
          description: Alive
          content:
            application/json:
              schema:
                type: object
                required: [status]
                properties:
                  status: {type: string, enum: [alive]}
  /readyz:
    get:
      summary: Readiness (the default scene, or with no default every scene, loaded and warmed up)
      operationId: readyz
      responses:
        "200":
          description: Ready
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Readiness"}
        "503":
          description: Warming up or shutting down
          headers:
            Retry-After:
              schema: {type: integer}
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Readiness"}
  /metrics:
    get:
      summary: Prometheus metrics (text exposition format; on --admin-addr instead when it is given)
      description: |
        On the public port (no --admin-addr), behind --admin-token-file's token when one is
        set (a Prometheus scrape config's `authorization` credentials), open when none is.
      operationId: metrics
      security: [{}, {adminToken: []}]
      responses:
        "401": {$ref: "#/components/responses/Unauthorized"}
        "200":
          description: Metrics
          content:
            text/plain:
              schema: {type: string}
  /openapi.yaml:
    get:
      summary: This document
      operationId: openapi
      responses:
        "200":
          description: The OpenAPI document
          content:
            application/yaml:
              schema: {type: object, description: "this document"}
components:
  securitySchemes:
    apiToken:
      type: http
      scheme: bearer
      description: "The token in the file given to --api-token-file; without that flag the API is open"
    adminToken:
      type: http
      scheme: bearer
      description: The token in the file given to --admin-token-file
  parameters:
    Scene:
      name: scene
      in: path
      required: true
      description: "A scene: the `effloc.scene` metadata of one model file"
      schema: {type: string}
    Refine:
      name: refine
      in: query
      required: false
      description: "Refine the pose against the scene's map: true or false; absent: the server's --refine (on by default). Scenes without a map answer the regressed pose either way."
      schema: {type: boolean}
    Intrinsics:
      name: intrinsics
      in: query
      required: false
      description: "The camera of the image as sent, `fx,fy,cx,cy` in pixels (pixel centres at integers); absent: the map's camera, scaled to the image's size (same aspect ratio only). Malformed or impossible values: 400 invalid_intrinsics; an image of another aspect ratio without them is answered with the regressed pose (refinement.reason unknown_camera)."
      schema: {type: string, pattern: "^[^,]+,[^,]+,[^,]+,[^,]+$"}
      example: "525,525,319.5,239.5"
  requestBodies:
    Image:
      required: true
      content:
        image/jpeg:
          schema: {type: string, format: binary}
        image/png:
          schema: {type: string, format: binary}
        application/octet-stream:
          schema: {type: string, format: binary}
        multipart/form-data:
          schema:
            type: object
            required: [image]
            properties:
              image: {type: string, format: binary}
  responses:
    Unauthorized:
      description: "With --api-token-file: missing or wrong bearer token (unauthorized)"
      headers:
        WWW-Authenticate:
          schema: {type: string}
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
    Relocalized:
      description: The camera pose
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Relocalization"}
    BadImage:
      description: "Empty body (empty_body), not a JPEG/PNG (unsupported_image_format), undecodable or truncated image, or a JPEG of more than 100 scans (undecodable_image), malformed multipart (bad_multipart, missing_image_field); a malformed query parameter (invalid_parameter) or intrinsics no camera has (invalid_intrinsics)"
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
    NoSuchScene:
      description: "No such scene (unknown_scene), or no scene named and no default scene (no_default_scene); `error.scenes` lists the scenes loaded"
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
    BodyTimeout:
      description: The body did not arrive within --request-timeout-ms (body_timeout), or fell below --min-upload-rate after its first second (body_too_slow)
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
    BodyTooLarge:
      description: Body over --max-body-bytes (body_too_large)
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
    UnsupportedMediaType:
      description: Content-Type is not an image type or multipart/form-data (unsupported_media_type)
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
    ImageUnprocessable:
      description: "Shorter side under --min-image-side (image_too_small) or more than --max-pixels pixels, checked from the header before decoding (image_too_large); a longer side over 10 times the shorter (image_too_elongated); a progressive JPEG whose scans x pixels pass 1.2 G (image_too_complex); or, on a server run with --refuse-out-of-scene, a frame that does not look like the scene (out_of_scene, with `error.confidence`)"
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
    InferenceFailed:
      description: Inference failed (inference_failed); the server keeps serving
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
    TooManyUploads:
      description: "This client address has --max-uploads-per-peer uploads, or --max-upload-bytes-per-peer bytes, arriving already (too_many_uploads); refused before the body is read; retry after Retry-After seconds, or send fewer at once"
      headers:
        Retry-After:
          schema: {type: integer}
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
    Unavailable:
      description: "Not ready yet or the scene still loading (not_ready), the scene's queue full or the memory budget (--max-inflight-bytes) held by admitted requests (overloaded), the scene has no working model (scene_unavailable), the scene not resident and cold loads at --max-cold-loads-per-minute (scene_loading; nothing was loaded or evicted), not answered within --request-timeout-ms (deadline_exceeded) or shutting down (shutting_down); retry after Retry-After seconds"
      headers:
        Retry-After:
          schema: {type: integer}
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
  schemas:
    Quaternion:
      type: object
      description: Unit quaternion, w first, w >= 0
      additionalProperties: false
      required: [w, x, y, z]
      properties:
        w: {type: number, minimum: 0}
        x: {type: number}
        y: {type: number}
        z: {type: number}
    Vector3:
      type: array
      items: {type: number}
      minItems: 3
      maxItems: 3
    ModelRef:
      type: object
      additionalProperties: false
      required: [name, variant, scene, trained, precision, version]
      properties:
        name: {type: string}
        variant: {type: string, description: "effloc | small | xs | tiny"}
        scene: {type: string}
        trained: {type: boolean, description: "false: seeded random weights, the poses are meaningless"}
        precision: {type: string, enum: [fp32, int8]}
        version: {type: string, description: "the model version that answered: the first 12 hex digits of its file's SHA-256"}
    Timing:
      type: object
      description: Milliseconds spent in each stage
      additionalProperties: false
      required: [load_ms, decode_ms, preprocess_ms, queue_ms, inference_ms, refine_ms, total_ms]
      properties:
        load_ms: {type: number, minimum: 0, description: "waiting for the scene's model to load (a scene not resident, --max-resident-bytes); 0 when resident"}
        decode_ms: {type: number, minimum: 0}
        preprocess_ms: {type: number, minimum: 0, description: "resize, crop and normalisation"}
        queue_ms: {type: number, minimum: 0, description: waiting for its batch to start}
        inference_ms: {type: number, minimum: 0, description: the batch's ONNX Runtime run}
        refine_ms: {type: number, minimum: 0, description: "what geometric refinement added after the network's answer, waiting for its place included (its features are extracted while the network runs, except with --refine-require-in-scene always; refinement.elapsed_ms is all of its work); 0 when it did not run"}
        total_ms: {type: number, minimum: 0, description: arrival to answer}
    Relocalization:
      type: object
      additionalProperties: false
      required: [position, orientation, log_quaternion, pose_source, model, batch_size, timing]
      properties:
        position:
          allOf: [{$ref: "#/components/schemas/Vector3"}]
          description: Camera position [x, y, z] in metres
        pose_source:
          type: string
          enum: [refined, regressed]
          description: "refined: the pose PnP found against the scene's map; regressed: the network's (no map, the request opted out, or refinement was not accepted: see refinement.reason)"
        regressed:
          type: object
          description: The network's pose, when the answer is the refined one
          additionalProperties: false
          required: [position, orientation]
          properties:
            position: {$ref: "#/components/schemas/Vector3"}
            orientation: {$ref: "#/components/schemas/Quaternion"}
        refinement: {$ref: "#/components/schemas/Refinement"}
        orientation: {$ref: "#/components/schemas/Quaternion"}
        log_quaternion:
          allOf: [{$ref: "#/components/schemas/Vector3"}]
          description: "The network's log-quaternion; orientation = qexp(log_quaternion) (with --pose fused: the answered orientation's)"
        model: {$ref: "#/components/schemas/ModelRef"}
        batch_size: {type: integer, minimum: 1, description: images in the inference batch this one ran in}
        timing: {$ref: "#/components/schemas/Timing"}
        confidence: {$ref: "#/components/schemas/Confidence"}
    Refinement:
      type: object
      description: What geometric refinement found (present when it ran)
      additionalProperties: false
      required: [matches, inliers, frames, elapsed_ms]
      properties:
        reason:
          type: string
          enum: [no_nearby_frames, few_matches, no_pose, few_inliers, low_inlier_ratio, focal_mismatch, planar, view_mismatch, unconfirmed, far_from_regressed, out_of_scene, unknown_camera]
          description: "Why the regressed pose answered (absent when the refined one did): too few matches or inliers, inliers on one plane in a small part of the image or in surroundings the mapped views around the pose do not show (view_mismatch), the frames around the pose found did not confirm it, it lay more than --refine-max-shift-m from the regressed pose, the network judged the frame out of the scene (by default asked only where the inliers lie on one plane: --refine-require-in-scene), or the image has another shape than the map's camera and the request gave no intrinsics"
        detail:
          type: object
          description: "The rejection's numbers, e.g. {inliers, min_inliers}, {shift_m, turn_deg}, {disagreement_m, disagreement_deg}"
        matches: {type: integer, minimum: 0, description: "2D-3D matches of the last pass"}
        inliers: {type: integer, minimum: 0, description: "PnP inliers among them"}
        reprojection_error_px: {type: number, minimum: 0, description: "RMS reprojection error of the inliers"}
        uncertainty:
          type: object
          description: "One standard deviation of the pose its inliers allow (first-order propagation of their residuals; absent without a pose): what the geometric confidence is built on"
          additionalProperties: false
          required: [position_m, rotation_deg]
          properties:
            position_m: {type: number, minimum: 0}
            rotation_deg: {type: number, minimum: 0}
        focal_ratio: {type: number, minimum: 0, description: "The focal length the inliers ask for, over the camera's (1: they agree; off by more than --refine-max-focal-error: reason focal_mismatch)"}
        plane_share: {type: number, minimum: 0, maximum: 1, description: "The largest share of the inliers within 2 cm of one plane"}
        coverage: {type: number, minimum: 0, maximum: 1, description: "The share of the image (an 8 x 6 grid's cells) that holds an inlier. Inliers 95 % on one plane covering less than --refine-min-planar-coverage: reason planar (a flat picture seen from another place supports a pose on its own)"}
        view_agreement: {type: number, minimum: -1, maximum: 1, description: "How well the image, seen from the pose, shows what the mapped frames nearest it show (the smallest over R, G, B of the correlation of a 40 x 30 grid's colours; 1: the same view; absent where the map carries no views or none overlaps the image). Inliers on one plane agreeing less than --refine-min-view-agreement: reason view_mismatch (the same picture hanging in another place)"}
        frames:
          type: array
          items: {type: string}
          description: The mapped training frames matched in the last pass
        elapsed_ms: {type: number, minimum: 0, description: "decoding, features, matching and PnP: the refinement's work, part of it done while the network ran"}
    Confidence:
      type: object
      description: |
        How far the pose can be trusted, from the model's scene index (the network's
        own descriptor of every training frame, with the frame's pose; added by
        `python -m effloc.index` or `python -m effloc.export --data`). Absent when the
        model has no index. Built from the similarity to the nearest training frames
        and the agreement of the pose with theirs, calibrated on held-out frames; for a
        refined pose of a calibrated map (`effloc map calibrate`), from its geometry.
      additionalProperties: false
      required: [score, in_scene, basis, nearest]
      properties:
        score: {type: number, minimum: 0, maximum: 1, description: "higher = more trustworthy; about 0.5 for a frame whose expected error is the network's typical one, near 1 for a refined pose of centimetres"}
        in_scene: {type: boolean, description: "the frame looks like the scene: its similarity reaches the model's threshold, which keeps 95 % of the calibration frames (or the scene's geometry confirmed its refined pose)"}
        basis:
          type: string
          enum: [descriptor, geometry]
          description: "What the confidence was built on: the network's descriptor (similarity to the nearest training frames, agreement with their poses), or the refined pose's geometry (its PnP inliers' deviation, calibrated by `effloc map calibrate`)"
        expected_error:
          type: object
          description: "The error frames with this evidence typically had on the calibration frames. Absent for a frame out of the scene: no calibration frame says what the error of a pose of elsewhere is"
          additionalProperties: false
          required: [position_m, rotation_deg]
          properties:
            position_m: {type: number, minimum: 0}
            rotation_deg: {type: number, minimum: 0, maximum: 180}
        nearest:
          type: object
          description: The most similar training frame
          additionalProperties: false
          required: [name, similarity, position, orientation]
          properties:
            name: {type: string, description: "its image, relative to the dataset root"}
            similarity: {type: number, minimum: -1, maximum: 1, description: cosine of the two descriptors}
            position: {$ref: "#/components/schemas/Vector3"}
            orientation: {$ref: "#/components/schemas/Quaternion"}
    ModelInfo:
      type: object
      description: "The model of a serving version. path, output, descriptor, translation, metadata and input's name and dtype are in the operator's list only (see listModels)."
      required: [name, variant, scene, trained, precision, input, preprocessing]
      properties:
        name: {type: string}
        variant: {type: string}
        scene: {type: string}
        trained: {type: boolean}
        precision: {type: string, enum: [fp32, int8], description: "int8: statically quantized (python -m effloc.export --precision int8)"}
        path: {type: string}
        input:
          type: object
          required: [shape]
          properties:
            name: {type: string}
            shape: {type: array, items: {}}
            dtype: {type: string}
        output:
          type: object
          required: [name, shape, dtype, layout]
          properties:
            name: {type: string}
            shape: {type: array, items: {}}
            dtype: {type: string}
            layout: {type: string}
        descriptor:
          type: object
          nullable: true
          description: "the image descriptor output of a model with a scene index; null without one"
          properties:
            name: {type: string}
            shape: {type: array, items: {}}
            dtype: {type: string}
        preprocessing:
          type: object
          required: [resize, crop, interpolation, mean, std]
          properties:
            resize: {type: integer}
            crop: {type: integer}
            interpolation: {type: string}
            mean: {type: array, items: {type: number}}
            std: {type: array, items: {type: number}}
        translation:
          type: object
          required: [mean, std]
          properties:
            mean: {type: array, items: {type: number}}
            std: {type: array, items: {type: number}}
        metadata:
          type: object
          additionalProperties: {type: string}
    SceneStatus:
      description: "One scene: its state and serving version, and (while a version serves) the model as ModelInfo describes it. A file that never loaded is listed by its file name's stem, failed (the operator's list says why)."
      allOf:
        - type: object
          description: "path, memory_bytes, error and scene_index are in the operator's list only (see listModels)"
          required: [scene, state, default, version]
          properties:
            scene: {type: string}
            state: {type: string, enum: [on_disk, loading, ready, failed], description: "on_disk: known from its file, loads on its first request (--max-resident-bytes, --preload)"}
            default: {type: boolean, description: "the scene of /v1/relocalize"}
            path: {type: string, description: the model file}
            version: {type: string, nullable: true, description: "the version serving now (first 12 hex digits of the file's SHA-256)"}
            memory_bytes: {type: integer, nullable: true, description: "resident memory the process grew by while this version loaded (approximate)"}
            error: {type: string, nullable: true, description: "why the newest file failed to load; the previous version, if any, keeps serving"}
            scene_index:
              type: object
              nullable: true
              description: "the serving version's scene index (its answers carry a confidence); null without one"
              properties:
                frames: {type: integer}
                dim: {type: integer}
                descriptor: {type: string}
                k: {type: integer}
                in_scene_threshold: {type: number}
                memory_bytes: {type: integer}
                calibration:
                  type: object
                  properties:
                    source: {type: string, description: "the held-out frames the confidence was calibrated on"}
                    frames: {type: integer}
                    typical_error_m: {type: number}
                    typical_error_deg: {type: number}
    ReloadOutcome:
      type: object
      additionalProperties: false
      required: [scene, version, previous_version, changed]
      properties:
        scene: {type: string}
        version: {type: string}
        previous_version: {type: string, nullable: true}
        changed: {type: boolean, description: "false: the file's bytes were the version already serving"}
    Readiness:
      type: object
      required: [status]
      properties:
        status: {type: string, enum: [warming_up, ready, shutting_down]}
    Error:
      type: object
      additionalProperties: false
      required: [error]
      properties:
        error:
          type: object
          additionalProperties: false
          required: [code, message]
          properties:
            code: {type: string}
            message: {type: string}
            confidence:
              type: object
              description: "with out_of_scene: the frame's score and similarity, and the scene's threshold"
              additionalProperties: false
              required: [score, in_scene, similarity, threshold]
              properties:
                score: {type: number, minimum: 0, maximum: 1}
                in_scene: {type: boolean}
                similarity: {type: number}
                threshold: {type: number}
