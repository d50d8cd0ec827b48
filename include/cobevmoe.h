/* cobevmoe C API: collaborative BEV perception on the GPU (docs/c-api.md).
 *
 * Link libcobevmoe_c.so (-lcobevmoe_c) or libcobevmoe_c.a (with -lm -lpthread -ldl), both
 * built by `cargo build --release -p cobevmoe-capi`. Hand-written; capi/tests/header.rs holds
 * every function and constant here to the Rust side (capi/src/lib.rs), both ways, and
 * capi/tests/c_api.rs every struct's size and field offsets.
 *
 * Conventions, every call:
 *  - returns a cbm_status (CBM_OK is 0), except the destroy calls, cbm_abi_version and
 *    cbm_last_error; its message is cbm_last_error() on the same thread;
 *  - NULL handles and NULL pointers are refused with CBM_ERR_INPUT (other invalid pointers
 *    cannot be detected: they are the caller's fault);
 *  - outputs go into caller-owned buffers: `out_len` always receives the bytes needed; `out`
 *    NULL asks for that size only; a smaller `capacity` is CBM_ERR_BUFFER_TOO_SMALL and the
 *    buffer is left untouched;
 *  - no Rust panic crosses into C: one is caught and returned as CBM_ERR_PANIC (an engine it
 *    happened in refuses every later call with CBM_ERR_PANIC: destroy it).
 * Thread-safety: an engine is used by one thread at a time (calls taking `cbm_engine *` need
 * exclusive access; calls taking `const cbm_engine *` may run concurrently with each other);
 * distinct engines (each its own GPU device) may run concurrently on distinct threads. Scenes
 * and frames are read-only after they are made: their getters may run on any threads at once.
 */
#ifndef COBEVMOE_H
#define COBEVMOE_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* Bumped by any change a compiled caller would notice; compare with cbm_abi_version(). */
#define CBM_ABI_VERSION 1

/* The default age limit of a received message against the ego's frame time: 100 ms. */
#define CBM_DEFAULT_MAX_AGE_US 100000

typedef int32_t cbm_status;
#define CBM_OK 0
#define CBM_ERR_INPUT 1            /* a bad argument, a bad scene or map, a bad ego input */
#define CBM_ERR_IO 2               /* a file that cannot be read */
#define CBM_ERR_MODEL 3            /* a weights file that is not a valid model */
#define CBM_ERR_GPU 4              /* no adapter, a device error, a limit of the adapter */
#define CBM_ERR_NON_FINITE 5       /* the model overflowed on this input: no result */
#define CBM_ERR_BUFFER_TOO_SMALL 6 /* out_len says how many bytes it takes */
#define CBM_ERR_PANIC 7            /* an internal error, caught */

/* Message map encodings (docs/message-format.md). */
#define CBM_ENCODING_F32 0
#define CBM_ENCODING_F16 1
#define CBM_ENCODING_INT8 2

/* What became of a received message (cbm_receipt.outcome). */
#define CBM_FUSED 0
#define CBM_REFUSED_MALFORMED 1
#define CBM_REFUSED_FINGERPRINT 2
#define CBM_REFUSED_SHAPE 3
#define CBM_REFUSED_STALE 4
#define CBM_REFUSED_FUTURE 5
#define CBM_REFUSED_DUPLICATE_AGENT 6
#define CBM_DROPPED_OUT_OF_RANGE 7
#define CBM_DROPPED_TOO_MANY_AGENTS 8
#define CBM_DROPPED_TILTED 9

typedef struct cbm_engine cbm_engine;
typedef struct cbm_scene cbm_scene;
typedef struct cbm_frame cbm_frame;

typedef struct cbm_model_info {
  uint32_t slots;          /* agents a frame fuses at most, the ego included */
  uint32_t channels;       /* C of a BEV map [C, H, W] */
  uint32_t height;         /* H */
  uint32_t width;          /* W */
  uint32_t heads;          /* segmentation heads */
  uint32_t class_map_size; /* S: each head's class map is S x S bytes */
  uint64_t fingerprint;    /* FNV-1a 64 of the weights file, as messages carry it */
} cbm_model_info;

typedef struct cbm_head_info {
  const char *name; /* "dynamic" (background, vehicle) or "static" (background, road, lane) */
  uint32_t classes;
  uint32_t size; /* S */
} cbm_head_info;

/* One vehicle's cameras: images [cameras, height, width, 3] RGB u8; per camera a row-major
 * 3x3 intrinsic matrix (pixels) and a row-major 4x4 camera-to-vehicle extrinsic matrix. */
typedef struct cbm_cameras {
  const uint8_t *images;
  uint32_t cameras;
  uint32_t height;
  uint32_t width;
  const double *intrinsics; /* cameras * 9 */
  const double *extrinsics; /* cameras * 16 */
} cbm_cameras;

/* The ego's side of a frame: exactly one of `map` (its BEV map [C, H, W], map_len values)
 * and `cameras` (its own cameras, encoded first) is non-NULL. */
typedef struct cbm_ego {
  uint32_t agent_id;
  double pose[6]; /* [x, y, z, roll, yaw, pitch]: metres, degrees, world frame */
  int64_t time_us; /* the frame's time on the clock the vehicles share */
  const float *map;
  size_t map_len;
  const cbm_cameras *cameras;
} cbm_ego;

/* One received message's bytes, as another vehicle sent them. */
typedef struct cbm_message {
  const uint8_t *data;
  size_t len;
} cbm_message;

typedef struct cbm_receipt {
  int32_t outcome;      /* CBM_FUSED, CBM_REFUSED_* or CBM_DROPPED_* */
  int32_t slot;         /* the slot it was fused in; -1 otherwise */
  int32_t has_agent_id; /* 1 when the bytes could be read as far as the sender's id */
  uint32_t agent_id;
  const char *text;     /* what became of it, in words; owned by the frame */
} cbm_receipt;

typedef struct cbm_frame_summary {
  uint32_t heads;
  uint32_t receipts;   /* one per message given, in that order */
  uint32_t slots_used; /* the ego and the messages fused */
} cbm_frame_summary;

/* One agent of a features scene: its map (owned by the scene) and its pose. */
typedef struct cbm_agent {
  const float *map;
  size_t map_len;
  double pose[6];
} cbm_agent;

/* Any thread. */
uint32_t cbm_abi_version(void);

/* The message of the last call on the calling thread ("" after a success); valid until the
 * next cbm_ call on this thread. Any thread. */
const char *cbm_last_error(void);

/* An engine from a weights file (.safetensors) on an adapter: NULL or "auto" (a GPU, else the
 * software adapter; COBEVMOE_ADAPTER overrides), "software", "gpu", or part of an adapter's
 * name. *out is NULL on failure. Errors: INPUT, IO, MODEL, GPU, PANIC. Any thread. */
cbm_status cbm_engine_create(const char *weights_path, const char *adapter, cbm_engine **out);

/* NULL is allowed. No other call on this engine may be running. */
void cbm_engine_destroy(cbm_engine *engine);

/* Errors: INPUT. Concurrent with other const calls on the engine. */
cbm_status cbm_engine_info(const cbm_engine *engine, cbm_model_info *out);
cbm_status cbm_engine_head(const cbm_engine *engine, uint32_t head, cbm_head_info *out);

/* One vehicle's cameras encoded into its message (the GPU's encoder, then the bytes). The
 * size depends only on the model and the encoding: with out NULL nothing is encoded.
 * Errors: INPUT, GPU, NON_FINITE, BUFFER_TOO_SMALL, PANIC. One thread at a time per engine. */
cbm_status cbm_encode_message(cbm_engine *engine, const cbm_cameras *cameras, uint32_t agent_id,
                              const double pose[6], int64_t timestamp_us, uint32_t encoding,
                              uint8_t *out, size_t capacity, size_t *out_len);

/* A message of a map the caller holds ([C, H, W], map_len values), with the model's
 * fingerprint. Host only. Errors: INPUT (a wrong length, a non-finite value, a pose out of
 * range), BUFFER_TOO_SMALL. Concurrent with other const calls on the engine. */
cbm_status cbm_message_from_map(const cbm_engine *engine, const float *map, size_t map_len,
                                uint32_t agent_id, const double pose[6], int64_t timestamp_us,
                                uint32_t encoding, uint8_t *out, size_t capacity,
                                size_t *out_len);

/* One frame: the ego's map or cameras plus the messages received, each checked (a malformed,
 * foreign, stale or duplicate message is refused, its receipt says why, and the frame is the
 * frame without it); messages older than max_age_us against ego->time_us are stale
 * (CBM_DEFAULT_MAX_AGE_US; at least 0). *out (NULL on failure) is freed by cbm_frame_destroy.
 * Only the ego's input can fail the frame. Errors: INPUT, GPU, NON_FINITE, PANIC. One thread
 * at a time per engine. */
cbm_status cbm_run_frame(cbm_engine *engine, const cbm_ego *ego, const cbm_message *messages,
                         size_t message_count, int64_t max_age_us, cbm_frame **out);

/* NULL is allowed. */
void cbm_frame_destroy(cbm_frame *frame);

/* Errors: INPUT. */
cbm_status cbm_frame_info(const cbm_frame *frame, cbm_frame_summary *out);
/* Message `index`'s receipt (its text lives as long as the frame). Errors: INPUT. */
cbm_status cbm_frame_receipt(const cbm_frame *frame, size_t index, cbm_receipt *out);
/* Head `head`'s class map: S x S bytes, row-major, the class per cell. Errors: INPUT,
 * BUFFER_TOO_SMALL. */
cbm_status cbm_frame_class_map(const cbm_frame *frame, uint32_t head, uint8_t *out,
                               size_t capacity, size_t *out_len);

/* A scene file (docs/scene-format.md), e.g. samples/world.scene.bin. Errors: INPUT, IO. */
cbm_status cbm_scene_open(const char *path, cbm_scene **out);
/* NULL is allowed. */
void cbm_scene_destroy(cbm_scene *scene);
cbm_status cbm_scene_agents(const cbm_scene *scene, uint32_t *out);
/* Agent `index` (0 the ego) of a features scene placed by poses: its map (valid while the
 * scene lives) and pose. Errors: INPUT. */
cbm_status cbm_scene_agent(const cbm_scene *scene, uint32_t index, cbm_agent *out);

#ifdef __cplusplus
}
#endif

#endif /* COBEVMOE_H */
