// gyrobench_stream.ino - stream analog gyro channels to gyrobench.
//
// Binary frames of docs/serial-protocol.md (version 1): COBS, 0x00 delimiter,
// CRC-32/ISO-HDLC, int16 samples, over USB CDC-ACM (Serial).  Any board with
// native USB and an Arduino core: Teensy 3.x/4.x, RP2040, SAMD21/51, ESP32-S2/S3.
//
// Timing: sample instant k is at t0 + k * PERIOD_US of micros(), read on
// schedule (not "as fast as the loop goes"), so the rows of a frame are
// PERIOD_US apart as the protocol requires (row r at t_us + r * PERIOD_US).
// ROWS rows make one frame; the frame carries the micros() of its row 0.
// If the loop falls behind by a whole period (USB stalled, host not reading),
// the frame so far is sent, the missed instants are skipped, and the next
// frame starts at the next instant on the grid: its t_us jumps, so the host
// counts exactly the rows lost.  seq goes up by one per frame sent.
//
// Budget (Teensy 4.0 at 600 MHz, analogRead ~ 5 us after analogReadAveraging(1)):
// NCH = 4 channels at 1 kHz is 20 us of ADC per ms; a 100-byte frame every
// 10 ms is ~0.1 ms of USB writes.  For 16 channels at 20 kHz use the ADC's DMA
// and call send_frame_int16() from the half-transfer interrupt instead.
//
// The bench config that reads it (docs/serial-driver.md):
//   [[serial]]
//   name = "adc4"          port = "/dev/ttyACM0"   mode = "binary"
//   channels = 4           format = "int16"        rate = 1000.0
//   rows = 10              scale = ...             units = "rad/s"
//
// tests/test_firmware.py compiles this file on the host (with a stand-in for
// Serial, micros() and analogRead()) and checks its bytes against the
// protocol's test vectors and the host decoder.

#include <stdint.h>
#include <stddef.h>

// ---- configuration -------------------------------------------------------
static const uint8_t  PINS[] = {A0, A1, A2, A3};         // one gyro output each
static const uint16_t NCH = sizeof(PINS) / sizeof(PINS[0]);
static const uint32_t PERIOD_US = 1000;                  // 1 kHz per channel
static const uint16_t ROWS = 10;                         // 100 frames/s
static const int16_t  ADC_MID = 512;                     // 10-bit ADC, mid-scale = 0 rate

// ---- CRC-32/ISO-HDLC (IEEE 802.3, zlib): reflected polynomial 0xEDB88320
static uint32_t crc_table[256];

static void crc32_init(void)
{
    for (uint32_t n = 0; n < 256; n++) {
        uint32_t c = n;
        for (int k = 0; k < 8; k++)
            c = (c & 1u) ? (c >> 1) ^ 0xEDB88320u : (c >> 1);
        crc_table[n] = c;
    }
}

// ---- streaming COBS (Cheshire & Baker 1999) with the running CRC
typedef struct {
    uint8_t  block[255];   // block[0] = code byte, block[1..n] = data
    uint8_t  n;            // data bytes in the pending block (0..254)
    uint32_t crc;          // running CRC register
} tx_t;

static void block_flush(tx_t *tx)
{
    tx->block[0] = (uint8_t)(tx->n + 1);
    Serial.write(tx->block, (size_t)tx->n + 1);
    tx->n = 0;
}

static void cobs_byte(tx_t *tx, uint8_t b)
{
    if (b == 0) {          // a zero ends the block
        block_flush(tx);
        return;
    }
    tx->block[++tx->n] = b;
    if (tx->n == 254)      // full block: code 255, no zero implied
        block_flush(tx);
}

static void put8(tx_t *tx, uint8_t b)
{
    tx->crc = crc_table[(tx->crc ^ b) & 0xFFu] ^ (tx->crc >> 8);
    cobs_byte(tx, b);
}
static void put16(tx_t *tx, uint16_t v) { put8(tx, (uint8_t)v); put8(tx, (uint8_t)(v >> 8)); }
static void put32(tx_t *tx, uint32_t v) { put16(tx, (uint16_t)v); put16(tx, (uint16_t)(v >> 16)); }

// One frame of int16 samples, rows x nch, row-major.
static void send_frame_int16(uint32_t seq, uint32_t t_us, uint16_t nch, uint16_t rows,
                             const int16_t *samples)
{
    tx_t tx;
    tx.n = 0;
    tx.crc = 0xFFFFFFFFu;
    put8(&tx, 0x47);       // magic 'G'
    put8(&tx, 0x01);       // version 1
    put8(&tx, 0x01);       // format 1 = int16
    put8(&tx, 0x00);       // flags
    put32(&tx, seq);
    put32(&tx, t_us);
    put16(&tx, nch);
    put16(&tx, rows);
    for (uint32_t i = 0; i < (uint32_t)rows * nch; i++)
        put16(&tx, (uint16_t)samples[i]);
    uint32_t crc = tx.crc ^ 0xFFFFFFFFu;
    for (int k = 0; k < 4; k++)           // CRC little-endian, not itself in the CRC
        cobs_byte(&tx, (uint8_t)(crc >> (8 * k)));
    block_flush(&tx);                     // the last block (may be just 0x01)
    Serial.write((uint8_t)0x00);          // frame delimiter
}

// ---- the sampler ---------------------------------------------------------
static int16_t  buf[ROWS * NCH];
static uint16_t row = 0;
static uint32_t seq = 0;
static uint32_t next_us;        // the next sample instant on the grid
static uint32_t frame_t_us;     // instant of row 0 of the frame being filled

static void flush_frame(void)
{
    if (row > 0)
        send_frame_int16(seq++, frame_t_us, NCH, row, buf);
    row = 0;
}

void setup()
{
    Serial.begin(2000000);      // the rate is ignored by USB CDC-ACM
    while (!Serial) { }         // wait for the host to open the port
    crc32_init();
    Serial.write((uint8_t)0x00);  // a clean start for a receiver listening to noise
    next_us = micros() + PERIOD_US;
}

void loop()
{
    uint32_t now = micros();
    if ((int32_t)(now - next_us) < 0)
        return;                                  // not yet: the next instant is ahead
    if ((uint32_t)(now - next_us) >= PERIOD_US) {
        // a whole period late: send what we have, skip the missed instants
        flush_frame();
        next_us += ((now - next_us) / PERIOD_US) * PERIOD_US;
    }
    if (row == 0)
        frame_t_us = next_us;
    int16_t *r = &buf[row * NCH];
    for (uint16_t c = 0; c < NCH; c++)
        r[c] = (int16_t)(analogRead(PINS[c]) - ADC_MID);
    next_us += PERIOD_US;
    if (++row == ROWS)
        flush_frame();
}
