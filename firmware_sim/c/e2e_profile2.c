/* E2E profile 2 protection: see e2e_profile2.h. */
#include "e2e_profile2.h"

#define CRC8_POLY 0x2Fu
#define CRC8_INIT 0xFFu
#define CRC8_XOR_OUT 0xFFu

static uint8_t crc8_byte(uint8_t crc, uint8_t byte)
{
    unsigned int c = (unsigned int)(crc ^ byte);
    for (int bit = 0; bit < 8; bit++) {
        c = (c & 0x80u) ? ((c << 1) ^ CRC8_POLY) : (c << 1);
    }
    return (uint8_t)(c & 0xFFu);
}

void e2e_p2_init(e2e_p2_state *state)
{
    state->has_last = 0;
    state->last = 0;
    state->has_candidate = 0;
    state->candidate = 0;
}

uint8_t e2e_p2_crc(const uint8_t *data, size_t len, uint8_t data_id)
{
    uint8_t crc = CRC8_INIT;
    for (size_t i = 1; i < len; i++) {
        crc = crc8_byte(crc, data[i]);
    }
    crc = crc8_byte(crc, data_id);
    return (uint8_t)(crc ^ CRC8_XOR_OUT);
}

void e2e_p2_protect(uint8_t *data, size_t len, uint8_t data_id, uint8_t counter)
{
    data[1] = (uint8_t)((data[1] & 0xF0u) | (counter & 0x0Fu));
    data[0] = e2e_p2_crc(data, len, data_id);
}

e2e_p2_status e2e_p2_check(e2e_p2_state *state, const uint8_t *data, size_t len, uint8_t data_id,
                           uint8_t max_delta)
{
    if (len < 2) {
        return E2E_P2_BAD_LENGTH;
    }
    if (e2e_p2_crc(data, len, data_id) != data[0]) {
        return E2E_P2_BAD_CRC;
    }
    uint8_t counter = (uint8_t)(data[1] & 0x0Fu);
    if (state->has_last) {
        uint8_t delta = (uint8_t)((counter - state->last) & 0x0Fu);
        if (delta == 0) {
            return E2E_P2_REPEATED;
        }
        if (delta > max_delta) {
            int continues = state->has_candidate &&
                            ((uint8_t)((counter - state->candidate) & 0x0Fu)) != 0 &&
                            ((uint8_t)((counter - state->candidate) & 0x0Fu)) <= max_delta;
            state->has_candidate = 1;
            state->candidate = counter;
            if (!continues) {
                return E2E_P2_GAP;
            }
        }
    }
    state->has_last = 1;
    state->last = counter;
    state->has_candidate = 0;
    return E2E_P2_OK;
}
