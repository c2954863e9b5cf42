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
paths:
  /v1/relocalize:
    post:
      summary: Relocalize one camera frame
      description: |
        The body is the encoded image (JPEG or PNG), or a multipart/form-data body
        whose field `image` holds it. The image is resized (shorter side), centre
        cropped and normalised exactly as the model's metadata says.
      operationId: relocalize
      requestBody:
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
        "200":
          description: The camera pose
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Relocalization"}
        "400":
          description: "Empty body (empty_body), not a JPEG/PNG (unsupported_image_format), undecodable or truncated image (undecodable_image), malformed multipart (bad_multipart, missing_image_field)"
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Error"}
        "408":
          description: The body did not arrive within --request-timeout-ms (body_timeout)
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Error"}
        "413":
          description: Body over --max-body-bytes (body_too_large)
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Error"}
        "415":
          description: Content-Type is not an image type or multipart/form-data (unsupported_media_type)
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Error"}
        "422":
          description: "Shorter side under --min-image-side (image_too_small) or more than --max-pixels pixels, checked from the header before decoding (image_too_large)"
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Error"}
        "500":
          description: Inference failed (inference_failed); the server keeps serving
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Error"}
        "503":
          description: "Not ready yet (not_ready), queue full (overloaded), not answered within --request-timeout-ms (deadline_exceeded) or shutting down (shutting_down); retry after Retry-After seconds"
          headers:
            Retry-After:
              schema: {type: integer}
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Error"}
  /v1/models:
    get:
      summary: The loaded model and its metadata
      operationId: listModels
      responses:
        "200":
          description: The model
          content:
            application/json:
              schema:
                type: object
                required: [models]
                properties:
                  models:
                    type: array
                    items: {$ref: "#/components/schemas/ModelInfo"}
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
      summary: Readiness (model loaded and warmed up)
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
      summary: Prometheus metrics (text exposition format)
      operationId: metrics
      responses:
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
              schema: {type: string}
components:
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
      required: [name, variant, scene, trained]
      properties:
        name: {type: string}
        variant: {type: string, description: "effloc | small | xs | tiny"}
        scene: {type: string}
        trained: {type: boolean, description: "false: seeded random weights, the poses are meaningless"}
    Timing:
      type: object
      description: Milliseconds spent in each stage
      additionalProperties: false
      required: [decode_ms, preprocess_ms, queue_ms, inference_ms, total_ms]
      properties:
        decode_ms: {type: number, minimum: 0}
        preprocess_ms: {type: number, minimum: 0, description: resize, crop and normalisation}
        queue_ms: {type: number, minimum: 0, description: waiting for its batch to start}
        inference_ms: {type: number, minimum: 0, description: the batch's ONNX Runtime run}
        total_ms: {type: number, minimum: 0, description: arrival to answer}
    Relocalization:
      type: object
      additionalProperties: false
      required: [position, orientation, log_quaternion, model, batch_size, timing]
      properties:
        position:
          allOf: [{$ref: "#/components/schemas/Vector3"}]
          description: Camera position [x, y, z] in metres
        orientation: {$ref: "#/components/schemas/Quaternion"}
        log_quaternion:
          allOf: [{$ref: "#/components/schemas/Vector3"}]
          description: The network's log-quaternion; orientation = qexp(log_quaternion)
        model: {$ref: "#/components/schemas/ModelRef"}
        batch_size: {type: integer, minimum: 1, description: images in the inference batch this one ran in}
        timing: {$ref: "#/components/schemas/Timing"}
    ModelInfo:
      type: object
      required: [name, variant, scene, trained, precision, input, output, preprocessing, translation, metadata]
      properties:
        name: {type: string}
        variant: {type: string}
        scene: {type: string}
        trained: {type: boolean}
        precision: {type: string, enum: [fp32, int8], description: "int8: statically quantized (python -m effloc.export --precision int8)"}
        path: {type: string}
        input:
          type: object
          required: [name, shape, dtype]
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
