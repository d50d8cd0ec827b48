/* The C API's flow (docs/c-api.md): an engine from a weights file; the ego's own map plus the
 * messages of the other vehicles (made here from a features scene's maps, as each vehicle would
 * make its own); one frame; the class maps written to a file, one head after another.
 *
 *   cobevmoe_example WEIGHTS SCENE OUT
 *
 * capi/tests/c_api.rs compiles it with the system compiler, runs it on the sample and holds
 * OUT to the Rust API's class maps. */
#include <stdio.h>
#include <stdlib.h>

#include "cobevmoe.h"

#define EGO_ID 10u
#define FRAME_TIME_US 5000000 /* the vehicles' shared clock */

static int fail(const char *what, cbm_status status) {
  fprintf(stderr, "%s failed (status %d): %s\n", what, (int)status, cbm_last_error());
  return 1;
}

int main(int argc, char **argv) {
  if (argc != 4) {
    fprintf(stderr, "usage: %s WEIGHTS SCENE OUT\n", argv[0]);
    return 2;
  }
  if (cbm_abi_version() != CBM_ABI_VERSION) {
    fprintf(stderr, "header ABI %d, library ABI %u\n", CBM_ABI_VERSION, cbm_abi_version());
    return 1;
  }
  int rc = 1;
  cbm_engine *engine = NULL;
  cbm_scene *scene = NULL;
  cbm_frame *frame = NULL;
  cbm_message *messages = NULL;
  uint8_t *map = NULL;
  uint32_t agents = 0, sent = 0;
  cbm_status s;

  if ((s = cbm_engine_create(argv[1], NULL, &engine)) != CBM_OK) {
    rc = fail("cbm_engine_create", s);
    goto done;
  }
  cbm_model_info info;
  if ((s = cbm_engine_info(engine, &info)) != CBM_OK) {
    rc = fail("cbm_engine_info", s);
    goto done;
  }
  printf("model: %u slots, maps [%u, %u, %u], %u heads of %u x %u, fingerprint %016llx\n",
         info.slots, info.channels, info.height, info.width, info.heads, info.class_map_size,
         info.class_map_size, (unsigned long long)info.fingerprint);

  if ((s = cbm_scene_open(argv[2], &scene)) != CBM_OK ||
      (s = cbm_scene_agents(scene, &agents)) != CBM_OK) {
    rc = fail("reading the scene", s);
    goto done;
  }
  cbm_agent ego_agent;
  if ((s = cbm_scene_agent(scene, 0, &ego_agent)) != CBM_OK) {
    rc = fail("cbm_scene_agent", s);
    goto done;
  }

  /* Each other vehicle's message, 20 ms before the ego's frame: size first, then the bytes. */
  messages = calloc(agents, sizeof *messages);
  if (!messages) goto done;
  for (uint32_t i = 1; i < agents; i++) {
    cbm_agent a;
    size_t len = 0;
    if ((s = cbm_scene_agent(scene, i, &a)) != CBM_OK ||
        (s = cbm_message_from_map(engine, a.map, a.map_len, EGO_ID + i, a.pose,
                                  FRAME_TIME_US - 20000, CBM_ENCODING_F32, NULL, 0, &len)) !=
            CBM_OK) {
      rc = fail("sizing a message", s);
      goto done;
    }
    uint8_t *bytes = malloc(len);
    if (!bytes) goto done;
    messages[sent].data = bytes;
    messages[sent].len = len;
    sent++;
    if ((s = cbm_message_from_map(engine, a.map, a.map_len, EGO_ID + i, a.pose,
                                  FRAME_TIME_US - 20000, CBM_ENCODING_F32, bytes, len, &len)) !=
        CBM_OK) {
      rc = fail("cbm_message_from_map", s);
      goto done;
    }
  }

  cbm_ego ego = {0};
  ego.agent_id = EGO_ID;
  for (int k = 0; k < 6; k++) ego.pose[k] = ego_agent.pose[k];
  ego.time_us = FRAME_TIME_US;
  ego.map = ego_agent.map;
  ego.map_len = ego_agent.map_len;
  if ((s = cbm_run_frame(engine, &ego, messages, sent, CBM_DEFAULT_MAX_AGE_US, &frame)) !=
      CBM_OK) {
    rc = fail("cbm_run_frame", s);
    goto done;
  }

  cbm_frame_summary fi;
  if ((s = cbm_frame_info(frame, &fi)) != CBM_OK) {
    rc = fail("cbm_frame_info", s);
    goto done;
  }
  for (uint32_t i = 0; i < fi.receipts; i++) {
    cbm_receipt r;
    if ((s = cbm_frame_receipt(frame, i, &r)) != CBM_OK) {
      rc = fail("cbm_frame_receipt", s);
      goto done;
    }
    printf("message %u from agent %u: %s\n", i, r.agent_id, r.text);
  }

  FILE *f = fopen(argv[3], "wb");
  if (!f) {
    perror(argv[3]);
    goto done;
  }
  for (uint32_t h = 0; h < fi.heads; h++) {
    size_t len = 0;
    if ((s = cbm_frame_class_map(frame, h, NULL, 0, &len)) != CBM_OK) {
      fclose(f);
      rc = fail("sizing a class map", s);
      goto done;
    }
    free(map);
    map = malloc(len);
    if (!map || (s = cbm_frame_class_map(frame, h, map, len, &len)) != CBM_OK) {
      fclose(f);
      rc = map ? fail("cbm_frame_class_map", s) : 1;
      goto done;
    }
    cbm_head_info head;
    if ((s = cbm_engine_head(engine, h, &head)) != CBM_OK) {
      fclose(f);
      rc = fail("cbm_engine_head", s);
      goto done;
    }
    size_t counts[8] = {0};
    for (size_t k = 0; k < len; k++) counts[map[k] < 8 ? map[k] : 7]++;
    printf("%s head: %zu cells;", head.name, len);
    for (uint32_t c = 0; c < head.classes && c < 8; c++) printf(" class %u: %zu", c, counts[c]);
    printf("\n");
    if (fwrite(map, 1, len, f) != len) {
      fclose(f);
      perror(argv[3]);
      goto done;
    }
  }
  if (fclose(f) != 0) {
    perror(argv[3]);
    goto done;
  }
  printf("fused %u slots; class maps written to %s\n", fi.slots_used, argv[3]);
  rc = 0;

done:
  free(map);
  for (uint32_t i = 0; i < sent; i++) free((void *)messages[i].data);
  free(messages);
  cbm_frame_destroy(frame);
  cbm_scene_destroy(scene);
  cbm_engine_destroy(engine);
  return rc;
}
