//! `policystop-health-probe [HOST:PORT] [--service NAME] [--timeout-ms N]`
//!
//! Calls `grpc.health.v1.Health/Check` over plaintext HTTP/2 and exits 0 when the answer is
//! SERVING, 1 otherwise (NOT_SERVING, an unknown service, a gRPC error, no answer in time, no
//! connection). The server image has neither Python nor grpc_health_probe; this is the image's
//! HEALTHCHECK. It speaks just enough HTTP/2 for one unary call: the client preface, SETTINGS (and
//! the ACK of the server's), one HEADERS frame with HPACK literals (no Huffman, no dynamic table),
//! one DATA frame, and it reads frames until the response message or the end of the stream.
//!
//! Default address 127.0.0.1:50051; default service "" (the whole server: SERVING once at least
//! one bundle is loaded, NOT_SERVING while draining).

use std::io::{Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::process::ExitCode;
use std::time::{Duration, Instant};

const DATA: u8 = 0x0;
const HEADERS: u8 = 0x1;
const RST_STREAM: u8 = 0x3;
const SETTINGS: u8 = 0x4;
const PING: u8 = 0x6;
const GOAWAY: u8 = 0x7;
const END_STREAM: u8 = 0x1;
const ACK: u8 = 0x1;
const END_HEADERS: u8 = 0x4;
const PADDED: u8 = 0x8;
const STREAM: u32 = 1;

const STATUS_NAMES: [&str; 4] = ["UNKNOWN", "SERVING", "NOT_SERVING", "SERVICE_UNKNOWN"];

fn main() -> ExitCode {
    let mut addr = "127.0.0.1:50051".to_owned();
    let mut service = String::new();
    let mut timeout_ms: u64 = 2000;
    let mut args = std::env::args().skip(1);
    while let Some(arg) = args.next() {
        match arg.as_str() {
            "--service" => service = args.next().unwrap_or_default(),
            "--timeout-ms" => timeout_ms = args.next().and_then(|v| v.parse().ok()).unwrap_or(timeout_ms),
            "-h" | "--help" => {
                println!("usage: policystop-health-probe [HOST:PORT] [--service NAME] [--timeout-ms N]");
                return ExitCode::SUCCESS;
            }
            _ => addr = arg,
        }
    }
    match check(&addr, &service, Duration::from_millis(timeout_ms)) {
        Ok(1) => {
            println!("{addr} service {service:?}: SERVING");
            ExitCode::SUCCESS
        }
        Ok(status) => {
            let name = STATUS_NAMES.get(status as usize).copied().unwrap_or("?");
            println!("{addr} service {service:?}: {name} ({status})");
            ExitCode::FAILURE
        }
        Err(why) => {
            println!("{addr} service {service:?}: {why}");
            ExitCode::FAILURE
        }
    }
}

fn check(addr: &str, service: &str, timeout: Duration) -> Result<u64, String> {
    let deadline = Instant::now() + timeout;
    let target = addr
        .to_socket_addrs()
        .map_err(|e| format!("cannot resolve: {e}"))?
        .next()
        .ok_or("cannot resolve: no address")?;
    let mut tcp = TcpStream::connect_timeout(&target, timeout).map_err(|e| format!("cannot connect: {e}"))?;
    tcp.set_nodelay(true).ok();
    tcp.set_write_timeout(Some(timeout)).ok();

    let mut out = Vec::with_capacity(256);
    out.extend_from_slice(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n");
    frame(&mut out, SETTINGS, 0, 0, &[]);
    let mut block = vec![0x83, 0x86]; // :method POST, :scheme http (static table 3 and 6)
    literal(&mut block, 4, b"/grpc.health.v1.Health/Check"); // :path
    literal(&mut block, 1, addr.as_bytes()); // :authority
    literal(&mut block, 31, b"application/grpc"); // content-type
    block.push(0x00); // te: trailers, a literal with a new name
    string(&mut block, b"te");
    string(&mut block, b"trailers");
    frame(&mut out, HEADERS, END_HEADERS, STREAM, &block);
    // HealthCheckRequest { service = 1 } behind the 5-byte gRPC message prefix.
    let mut message = Vec::new();
    if !service.is_empty() {
        message.push(0x0a);
        varint(&mut message, service.len() as u64);
        message.extend_from_slice(service.as_bytes());
    }
    let mut body = vec![0u8];
    body.extend_from_slice(&(message.len() as u32).to_be_bytes());
    body.extend_from_slice(&message);
    frame(&mut out, DATA, END_STREAM, STREAM, &body);
    tcp.write_all(&out).map_err(|e| format!("write failed: {e}"))?;

    let mut response = Vec::new();
    loop {
        let left = deadline.checked_duration_since(Instant::now()).filter(|d| !d.is_zero());
        tcp.set_read_timeout(Some(left.ok_or("no answer in time")?)).ok();
        let mut head = [0u8; 9];
        read(&mut tcp, &mut head)?;
        let len = u32::from_be_bytes([0, head[0], head[1], head[2]]) as usize;
        let (kind, flags) = (head[3], head[4]);
        let stream = u32::from_be_bytes([head[5], head[6], head[7], head[8]]) & 0x7fff_ffff;
        if len > 1 << 20 {
            return Err(format!("frame of {len} bytes"));
        }
        let mut payload = vec![0u8; len];
        read(&mut tcp, &mut payload)?;
        match kind {
            SETTINGS if flags & ACK == 0 => {
                let mut ack = Vec::new();
                frame(&mut ack, SETTINGS, ACK, 0, &[]);
                tcp.write_all(&ack).map_err(|e| format!("write failed: {e}"))?;
            }
            PING if flags & ACK == 0 => {
                let mut pong = Vec::new();
                frame(&mut pong, PING, ACK, 0, &payload);
                tcp.write_all(&pong).map_err(|e| format!("write failed: {e}"))?;
            }
            GOAWAY => return Err("the server sent GOAWAY".into()),
            RST_STREAM if stream == STREAM => return Err("the server reset the stream".into()),
            DATA if stream == STREAM => {
                let data = if flags & PADDED != 0 {
                    let pad = *payload.first().ok_or("bad padding")? as usize;
                    payload.get(1..payload.len().saturating_sub(pad)).ok_or("bad padding")?
                } else {
                    &payload[..]
                };
                response.extend_from_slice(data);
                if response.len() >= 5 {
                    let size = u32::from_be_bytes([response[1], response[2], response[3], response[4]]) as usize;
                    if response.len() >= 5 + size {
                        return Ok(status_field(&response[5..5 + size]));
                    }
                }
                if flags & END_STREAM != 0 {
                    return Err("truncated response".into());
                }
            }
            HEADERS if stream == STREAM && flags & END_STREAM != 0 => {
                // Trailers without a message: a gRPC error (NOT_FOUND for an unknown service).
                return Err("gRPC error, no response message (unknown service?)".into());
            }
            _ => {}
        }
    }
}

/// HealthCheckResponse.status (field 1, varint); proto3 leaves out 0 (UNKNOWN).
fn status_field(mut msg: &[u8]) -> u64 {
    while !msg.is_empty() {
        let (key, rest) = read_varint(msg);
        msg = rest;
        match key & 7 {
            0 => {
                let (value, rest) = read_varint(msg);
                if key >> 3 == 1 {
                    return value;
                }
                msg = rest;
            }
            2 => {
                let (len, rest) = read_varint(msg);
                msg = rest.get(len as usize..).unwrap_or(&[]);
            }
            5 => msg = msg.get(4..).unwrap_or(&[]),
            1 => msg = msg.get(8..).unwrap_or(&[]),
            _ => break,
        }
    }
    0
}

fn read_varint(buf: &[u8]) -> (u64, &[u8]) {
    let mut value = 0u64;
    for (i, byte) in buf.iter().enumerate().take(10) {
        value |= u64::from(byte & 0x7f) << (7 * i);
        if byte & 0x80 == 0 {
            return (value, &buf[i + 1..]);
        }
    }
    (value, &[])
}

fn read(tcp: &mut TcpStream, buf: &mut [u8]) -> Result<(), String> {
    tcp.read_exact(buf).map_err(|e| match e.kind() {
        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut => "no answer in time".to_owned(),
        _ => format!("read failed: {e}"),
    })
}

fn frame(out: &mut Vec<u8>, kind: u8, flags: u8, stream: u32, payload: &[u8]) {
    out.extend_from_slice(&(payload.len() as u32).to_be_bytes()[1..]);
    out.push(kind);
    out.push(flags);
    out.extend_from_slice(&stream.to_be_bytes());
    out.extend_from_slice(payload);
}

/// HPACK integer with an N-bit prefix whose high bits are `first`.
fn integer(out: &mut Vec<u8>, first: u8, prefix_bits: u32, mut value: u64) {
    let max = (1u64 << prefix_bits) - 1;
    if value < max {
        out.push(first | value as u8);
        return;
    }
    out.push(first | max as u8);
    value -= max;
    while value >= 128 {
        out.push((value % 128) as u8 | 0x80);
        value /= 128;
    }
    out.push(value as u8);
}

/// A literal header field without indexing whose name is static-table entry `index`.
fn literal(out: &mut Vec<u8>, index: u64, value: &[u8]) {
    integer(out, 0x00, 4, index);
    string(out, value);
}

fn string(out: &mut Vec<u8>, value: &[u8]) {
    integer(out, 0x00, 7, value.len() as u64); // H = 0: no Huffman coding
    out.extend_from_slice(value);
}

fn varint(out: &mut Vec<u8>, mut value: u64) {
    while value >= 0x80 {
        out.push(value as u8 | 0x80);
        value >>= 7;
    }
    out.push(value as u8);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hpack_integers_follow_rfc7541_examples() {
        let mut out = Vec::new();
        integer(&mut out, 0, 5, 10); // C.1.1
        assert_eq!(out, [0x0a]);
        out.clear();
        integer(&mut out, 0, 5, 1337); // C.1.2
        assert_eq!(out, [0x1f, 0x9a, 0x0a]);
        out.clear();
        literal(&mut out, 31, b"application/grpc"); // content-type: index 31 needs a second byte
        assert_eq!(&out[..3], [0x0f, 0x10, 16]);
    }

    #[test]
    fn status_is_read_from_the_response_message() {
        assert_eq!(status_field(&[0x08, 0x01]), 1);
        assert_eq!(status_field(&[0x08, 0x02]), 2);
        assert_eq!(status_field(&[]), 0); // proto3 leaves UNKNOWN out
        assert_eq!(status_field(&[0x12, 0x01, 0x41, 0x08, 0x01]), 1); // an unknown field first
    }

    #[test]
    fn frames_have_the_nine_byte_header() {
        let mut out = Vec::new();
        frame(&mut out, DATA, END_STREAM, STREAM, &[0, 0, 0, 0, 0]);
        assert_eq!(out[..9], [0, 0, 5, DATA, END_STREAM, 0, 0, 0, 1]);
    }
}
