/*
 * E2E profile 2 protection of the project's CAN frames, for real firmware: the same check as the
 * Python codec (hil/bus/codec.py), in C99 with no dependencies.
 *
 * Layout, as in dbc/ehs_hil.dbc: byte 0 is E2E_CRC, the low nibble of byte 1 is E2E_Counter.
 * The CRC is CRC-8 AUTOSAR (poly 0x2F, init 0xFF, xor out 0xFF) over bytes 1..len-1 followed by
 * the message's E2E_DataID. Pack the signals with the code `cantools generate_c_source` makes from
 * the DBC, then call e2e_p2_protect(); on reception call e2e_p2_check() before unpacking.
 */
#ifndef E2E_PROFILE2_H
#define E2E_PROFILE2_H

#include <stddef.h>
#include <stdint.h>

typedef enum {
    E2E_P2_OK = 0,          /* accept the frame */
    E2E_P2_BAD_LENGTH = 1,  /* shorter than 2 bytes */
    E2E_P2_BAD_CRC = 2,
    E2E_P2_REPEATED = 3,    /* the same counter as the last accepted frame */
    E2E_P2_GAP = 4          /* the counter jumped by more than max_delta */
} e2e_p2_status;

/* The receiver's state of one message; zero-initialise it (or call e2e_p2_init). */
typedef struct {
    uint8_t has_last;   /* a frame was accepted */
    uint8_t last;       /* its counter */
    uint8_t has_candidate;
    uint8_t candidate;  /* the counter of the last frame rejected as a gap */
} e2e_p2_state;

void e2e_p2_init(e2e_p2_state *state);

/* The CRC of data[1..len-1] and data_id. */
uint8_t e2e_p2_crc(const uint8_t *data, size_t len, uint8_t data_id);

/* Write the alive counter (0..15) into byte 1's low nibble and the CRC into byte 0. */
void e2e_p2_protect(uint8_t *data, size_t len, uint8_t data_id, uint8_t counter);

/*
 * Check a received frame. The first frame is accepted whatever its counter; a counter equal to
 * the last accepted one is a repeat; one advanced by more than max_delta (1..14) is a gap. After a
 * real loss the receiver re-synchronises when the next frame continues from the rejected one, so
 * a single stray frame cannot break the sequence. Only an accepted frame moves the state on.
 */
e2e_p2_status e2e_p2_check(e2e_p2_state *state, const uint8_t *data, size_t len, uint8_t data_id,
                           uint8_t max_delta);

#endif
