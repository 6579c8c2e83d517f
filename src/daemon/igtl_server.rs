//! The OpenIGTLink server (`[igtl] enabled`): each tracked frame as 3D Slicer and PLUS clients
//! expect it — TRANSFORM `ImageToReference` (its drift-corrected pose), TRANSFORM
//! `ImageToSensorless` (the images' own track), IMAGE `Image_Reference` (its 8-bit
//! B-mode with the same ImageToReference in the image header) — and a STATUS once a second,
//! to every connected client (docs/openigtlink.md). Messages come from [`crate::igtl`].
//!
//! Off the frame path: the tracking stage hands each tracked frame's envelope over a wait-free
//! queue into one of a few buffers ([`ImageTap`]), the publishing stage each first pose it sent
//! ([`PoseTap`]); nothing there waits or allocates. The `igtl` thread pairs them, encodes each
//! message once and queues it to every client, a bounded queue each: a client that reads slower
//! than the frames come loses its oldest messages (counted), a vanished one is dropped; neither
//! slows anything else. This thread allocates per message (it is not on the frame path).

use super::pipeline::Counters;
use crate::capture::sequence::BMODE_DYNAMIC_RANGE_DB;
use crate::config::IgtlConfig;
use crate::igtl::{status, Image, MessageWriter};
use crate::publish::payload::from_wire;
use crate::publish::PoseSample;
use crate::shutdown::Shutdown;
use crate::signal::{EnvelopeFrame, EnvelopeGeometry};
use freehand_clock::HostTime;
use std::collections::VecDeque;
use std::io::{ErrorKind, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::{JoinHandle, Thread};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// Envelope buffers between the tracking stage and the server.
const IMAGE_BUFFERS: usize = 8;
/// First poses queued from the publishing stage.
const POSE_QUEUE: usize = 4096;
/// Device names.
pub const TRANSFORM_DEVICE: &str = "ImageToReference";
pub const SENSORLESS_DEVICE: &str = "ImageToSensorless";
pub const IMAGE_DEVICE: &str = "Image_Reference";
pub const STATUS_DEVICE: &str = "freehand";

/// The tracking stage's side: each tracked frame's envelope copied into a free buffer.
pub struct ImageTap {
    queue: rtrb::Producer<EnvelopeFrame>,
    free: rtrb::Consumer<EnvelopeFrame>,
    spare: Vec<EnvelopeFrame>,
    geometry: Option<EnvelopeGeometry>,
    counters: Arc<IgtlCounters>,
    server: Thread,
}

impl ImageTap {
    /// Hands over the frame (acquired at `envelope.committed`'s frame time `acquired`); false
    /// when no buffer is free (the server is behind: the frame's IMAGE is not sent).
    pub fn frame(&mut self, envelope: &EnvelopeFrame, acquired: HostTime) -> bool {
        if self.geometry != Some(envelope.geometry) {
            // The first frame, or a producer restarted with another geometry: buffers of this
            // one (warm-up; the old ones are dropped as they come back).
            self.geometry = Some(envelope.geometry);
            self.spare.clear();
            self.spare
                .extend((0..IMAGE_BUFFERS).map(|_| envelope.clone()));
        }
        let buffer = self.spare.pop().or_else(|| {
            std::iter::from_fn(|| self.free.pop().ok()).find(|b| b.geometry == envelope.geometry)
        });
        let Some(mut b) = buffer else {
            self.counters.images_skipped.fetch_add(1, Ordering::Relaxed);
            return false;
        };
        b.frame_number = envelope.frame_number;
        b.ring_index = envelope.ring_index;
        b.digitiser_ticks = envelope.digitiser_ticks;
        // The frame's acquisition time, which its pose carries (the pairing key).
        b.committed = acquired;
        b.data.copy_from_slice(&envelope.data);
        if let Err(rtrb::PushError::Full(b)) = self.queue.push(b) {
            self.spare.push(b);
            self.counters.images_skipped.fetch_add(1, Ordering::Relaxed);
            return false;
        }
        self.server.unpark();
        true
    }
}

/// The publishing stage's side: each first pose sent.
pub struct PoseTap {
    queue: rtrb::Producer<PoseSample>,
    counters: Arc<IgtlCounters>,
    server: Thread,
}

impl PoseTap {
    pub fn sent(&mut self, pose: &PoseSample) {
        if pose.revision != 0 {
            return;
        }
        if self.queue.push(*pose).is_err() {
            self.counters.poses_skipped.fetch_add(1, Ordering::Relaxed);
        }
        self.server.unpark();
    }
}

#[derive(Debug, Default)]
struct IgtlCounters {
    images_skipped: AtomicU64,
    poses_skipped: AtomicU64,
}

/// A connected client and what waits to be written to it.
struct Client {
    stream: TcpStream,
    peer: SocketAddr,
    queue: VecDeque<Arc<Vec<u8>>>,
    /// Bytes of the queue's front already written.
    written: usize,
    dropped: u64,
    sent: u64,
}

impl Client {
    /// Queues a message; a full queue loses its oldest message not begun.
    fn queue(&mut self, message: &Arc<Vec<u8>>, capacity: usize) {
        if self.queue.len() >= capacity {
            let oldest = if self.written > 0 { 1 } else { 0 };
            self.queue.remove(oldest);
            self.dropped += 1;
        }
        self.queue.push_back(message.clone());
    }

    /// Writes what the socket takes now and discards what the client sent; false when the
    /// client is gone.
    fn pump(&mut self, scratch: &mut [u8]) -> bool {
        loop {
            match self.stream.read(scratch) {
                Ok(0) => return false,
                Ok(_) => continue,
                Err(e) if e.kind() == ErrorKind::WouldBlock => break,
                Err(e) if e.kind() == ErrorKind::Interrupted => continue,
                Err(_) => return false,
            }
        }
        while let Some(front) = self.queue.front() {
            match self.stream.write(&front[self.written..]) {
                Ok(0) => return false,
                Ok(n) => {
                    self.written += n;
                    if self.written == front.len() {
                        self.queue.pop_front();
                        self.written = 0;
                        self.sent += 1;
                    }
                }
                Err(e) if e.kind() == ErrorKind::WouldBlock => break,
                Err(e) if e.kind() == ErrorKind::Interrupted => continue,
                Err(_) => return false,
            }
        }
        true
    }
}

/// The server's thread and the taps that feed it.
pub struct IgtlServer {
    pub images: ImageTap,
    pub poses: PoseTap,
    pub thread: JoinHandle<()>,
}

/// Listens on `config.address` (an error when it cannot: the port taken, say) and starts the
/// `igtl` thread, which runs until the shutdown is triggered and the publishing stage has
/// ended (`published`), then flushes what its clients can take within a second.
pub fn start(
    config: &IgtlConfig,
    counters: Arc<Counters>,
    shutdown: &Shutdown,
) -> std::io::Result<IgtlServer> {
    let address: SocketAddr = config.address.parse().map_err(|_| {
        std::io::Error::other(format!(
            "igtl.address: \"{}\" is not an address",
            config.address
        ))
    })?;
    let listener = TcpListener::bind(address).map_err(|e| {
        std::io::Error::new(
            e.kind(),
            format!("OpenIGTLink server: cannot listen on {address}: {e}"),
        )
    })?;
    listener.set_nonblocking(true)?;
    tracing::info!(%address, "OpenIGTLink server listening");
    let (images_tx, images_rx) = rtrb::RingBuffer::new(IMAGE_BUFFERS);
    let (free_tx, free_rx) = rtrb::RingBuffer::new(IMAGE_BUFFERS);
    let (poses_tx, poses_rx) = rtrb::RingBuffer::new(POSE_QUEUE);
    let shared = Arc::new(IgtlCounters::default());
    let capacity = config.client_queue;
    let thread = {
        let (shutdown, shared) = (shutdown.clone(), shared.clone());
        std::thread::Builder::new()
            .name("igtl".into())
            .spawn(move || {
                let mut server = Server {
                    listener,
                    clients: Vec::new(),
                    capacity,
                    writer: MessageWriter::default(),
                    pending: VecDeque::new(),
                    spare_pixels: Vec::new(),
                    free: free_tx,
                    unpaired: 0,
                    without_image: 0,
                    geometry: None,
                    unix_offset_ns: unix_now_ns() as i128 - HostTime::now().as_nanos() as i128,
                    counters,
                    shared,
                };
                server.run(images_rx, poses_rx, &shutdown);
            })?
    };
    let server = thread.thread().clone();
    Ok(IgtlServer {
        images: ImageTap {
            queue: images_tx,
            free: free_rx,
            spare: Vec::with_capacity(IMAGE_BUFFERS),
            geometry: None,
            counters: shared.clone(),
            server: server.clone(),
        },
        poses: PoseTap {
            queue: poses_tx,
            counters: shared,
            server,
        },
        thread,
    })
}

fn unix_now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// A frame's B-mode image waiting for its first pose.
struct PendingImage {
    frame: u64,
    acquired_ns: u64,
    geometry: EnvelopeGeometry,
    pixels: Vec<u8>,
}

/// How long an image waits for its frame's first pose (beyond the sweep-start window, which
/// holds first poses back: `[tracking] window_s`, 0.3 s by default), and at most how many wait.
const PENDING_FOR: Duration = Duration::from_secs(2);
const MAX_PENDING: usize = 512;

struct Server {
    listener: TcpListener,
    clients: Vec<Client>,
    capacity: usize,
    writer: MessageWriter,
    /// B-mode images waiting for their frame's first pose, oldest first.
    pending: VecDeque<PendingImage>,
    spare_pixels: Vec<Vec<u8>>,
    free: rtrb::Producer<EnvelopeFrame>,
    /// Images given up (no first pose came in time), first poses sent without their image.
    unpaired: u64,
    without_image: u64,
    /// The geometry of the last image sent.
    geometry: Option<EnvelopeGeometry>,
    /// Unix time minus the host's monotonic clock (the headers' timestamps are Unix time).
    unix_offset_ns: i128,
    counters: Arc<Counters>,
    shared: Arc<IgtlCounters>,
}

impl Server {
    fn run(
        &mut self,
        mut images: rtrb::Consumer<EnvelopeFrame>,
        mut poses: rtrb::Consumer<PoseSample>,
        shutdown: &Shutdown,
    ) {
        let mut scratch = vec![0u8; 4096];
        let mut last_status: Option<Instant> = None;
        let mut flush_until: Option<Instant> = None;
        loop {
            let ended = shutdown.is_triggered()
                && self.counters.publishing_finished.load(Ordering::Acquire);
            self.accept();
            while let Ok(pose) = poses.pop() {
                // A frame's envelope is handed over before its pose is made: taken after the
                // pose, it is there.
                self.take_images(&mut images);
                self.frame(&pose);
            }
            self.take_images(&mut images);
            if last_status.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
                last_status = Some(Instant::now());
                self.status(if ended {
                    status::DISCONNECTED
                } else {
                    status::OK
                });
            }
            self.clients.retain_mut(|c| {
                let alive = c.pump(&mut scratch);
                if !alive {
                    tracing::info!(peer = %c.peer, sent = c.sent, dropped = c.dropped, "OpenIGTLink client gone");
                }
                alive
            });
            if ended && poses.is_empty() {
                let until = *flush_until.get_or_insert(Instant::now() + Duration::from_secs(1));
                if self.clients.iter().all(|c| c.queue.is_empty()) || Instant::now() >= until {
                    break;
                }
            }
            std::thread::park_timeout(Duration::from_millis(5));
        }
        for c in &self.clients {
            tracing::info!(peer = %c.peer, sent = c.sent, dropped = c.dropped, unsent = c.queue.len(), "OpenIGTLink client closed");
        }
        tracing::info!(
            images_skipped = self.shared.images_skipped.load(Ordering::Relaxed),
            poses_skipped = self.shared.poses_skipped.load(Ordering::Relaxed),
            images_unpaired = self.unpaired,
            poses_without_image = self.without_image,
            "OpenIGTLink server stopped"
        );
    }

    /// The envelopes handed over, each made its B-mode image at once (its buffer goes back):
    /// a frame's first pose can come a sweep-start window after it (docs/pose-stream.md).
    fn take_images(&mut self, images: &mut rtrb::Consumer<EnvelopeFrame>) {
        while let Ok(envelope) = images.pop() {
            let g = envelope.geometry;
            let mut pixels = self.spare_pixels.pop().unwrap_or_default();
            pixels.resize(g.vectors as usize * g.samples as usize, 0);
            envelope.bmode_rows(BMODE_DYNAMIC_RANGE_DB, &mut pixels);
            let acquired_ns = envelope.committed.as_nanos();
            self.pending.push_back(PendingImage {
                frame: envelope.frame_number,
                acquired_ns,
                geometry: g,
                pixels,
            });
            let _ = self.free.push(envelope);
            // Older than any first pose still to come, or too many: given up.
            while self.pending.front().is_some_and(|p| {
                acquired_ns.saturating_sub(p.acquired_ns) > PENDING_FOR.as_nanos() as u64
            }) || self.pending.len() > MAX_PENDING
            {
                let old = self.pending.pop_front().expect("a front");
                self.unpaired += 1;
                self.spare_pixels.push(old.pixels);
            }
        }
    }

    fn accept(&mut self) {
        loop {
            match self.listener.accept() {
                Ok((stream, peer)) => {
                    if stream.set_nonblocking(true).is_err() {
                        continue;
                    }
                    let _ = stream.set_nodelay(true);
                    tracing::info!(%peer, "OpenIGTLink client connected");
                    self.clients.push(Client {
                        stream,
                        peer,
                        queue: VecDeque::with_capacity(self.capacity),
                        written: 0,
                        dropped: 0,
                        sent: 0,
                    });
                }
                Err(e) if e.kind() == ErrorKind::WouldBlock => return,
                Err(e) => {
                    tracing::warn!(error = %e, "OpenIGTLink server: accept failed");
                    return;
                }
            }
        }
    }

    fn broadcast(&mut self, message: Vec<u8>) {
        let message = Arc::new(message);
        for c in &mut self.clients {
            c.queue(&message, self.capacity);
        }
    }

    fn unix_ns(&self, host_ns: u64) -> u64 {
        (host_ns as i128 + self.unix_offset_ns).max(0) as u64
    }

    /// A frame's first pose: its IMAGE (when its envelope came) and its two TRANSFORMs.
    fn frame(&mut self, pose: &PoseSample) {
        // First poses come in frame order: images older than this one will get none.
        while self
            .pending
            .front()
            .is_some_and(|e| e.acquired_ns < pose.acquired_ns)
        {
            let old = self.pending.pop_front().expect("a front");
            self.unpaired += 1;
            self.spare_pixels.push(old.pixels);
        }
        let at = self.unix_ns(pose.acquired_ns);
        let corrected = from_wire(pose.corrected_translation_mm, pose.corrected_rotation_wxyz);
        let sensorless = from_wire(
            pose.sensorless_translation_mm,
            pose.sensorless_rotation_wxyz,
        );
        let matching = self
            .pending
            .front()
            .is_some_and(|e| e.acquired_ns == pose.acquired_ns && e.frame == pose.frame);
        if matching {
            let image = self.pending.pop_front().expect("matching");
            let g = image.geometry;
            self.geometry = Some(g);
            let image_to_probe = g.image_to_probe();
            let ijk_to_world = corrected.to_homogeneous() * image_to_probe;
            let mut out = Vec::with_capacity(image.pixels.len() + 200);
            self.writer.image(
                &mut out,
                IMAGE_DEVICE,
                at,
                &Image {
                    width: g.vectors.min(u16::MAX as u32) as u16,
                    height: g.samples.min(u16::MAX as u32) as u16,
                    pixels: &image.pixels,
                    ijk_to_world: &ijk_to_world,
                },
            );
            self.spare_pixels.push(image.pixels);
            self.broadcast(out);
            self.transforms(at, &corrected, &sensorless, &image_to_probe);
        } else if let Some(g) = self.geometry {
            self.without_image += 1;
            // The frame's envelope was not handed over (the server was behind): its
            // transforms still go, with the images' geometry so far.
            self.transforms(at, &corrected, &sensorless, &g.image_to_probe());
        }
    }

    fn transforms(
        &mut self,
        at: u64,
        corrected: &nalgebra::Isometry3<f64>,
        sensorless: &nalgebra::Isometry3<f64>,
        image_to_probe: &nalgebra::Matrix4<f64>,
    ) {
        for (device, pose) in [
            (TRANSFORM_DEVICE, corrected),
            (SENSORLESS_DEVICE, sensorless),
        ] {
            let mut out = Vec::with_capacity(128);
            self.writer.transform(
                &mut out,
                device,
                at,
                &(pose.to_homogeneous() * image_to_probe),
            );
            self.broadcast(out);
        }
    }

    /// STATUS: the pipeline's state in one line.
    fn status(&mut self, code: u16) {
        let c = &self.counters;
        let n = |a: &AtomicU64| a.load(Ordering::Relaxed);
        let text = format!(
            "frames tracked {}, poses published {}, sweep {}",
            n(&c.tracked),
            n(&c.poses_published),
            c.sweep.load(Ordering::Relaxed)
        );
        let mut out = Vec::with_capacity(128);
        let name = if code == status::OK { "" } else { "stopping" };
        self.writer
            .status(&mut out, STATUS_DEVICE, unix_now_ns(), code, name, &text);
        self.broadcast(out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_client_that_never_reads_keeps_the_newest_messages_up_to_its_queue_and_counts_the_rest() {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let peer = TcpStream::connect(listener.local_addr().unwrap()).unwrap();
        let (stream, addr) = listener.accept().unwrap();
        stream.set_nonblocking(true).unwrap();
        let mut client = Client {
            stream,
            peer: addr,
            queue: VecDeque::new(),
            written: 0,
            dropped: 0,
            sent: 0,
        };
        let mut scratch = [0u8; 64];
        let capacity = 8;
        // 1 MB messages: the socket's buffers take a few, the queue the next eight.
        let n = 64;
        for k in 0..n {
            let message = Arc::new(vec![k as u8; 1 << 20]);
            client.queue(&message, capacity);
            assert!(client.pump(&mut scratch), "the client is there");
            assert!(client.queue.len() <= capacity);
        }
        assert!(client.sent < 16, "{} sent into the socket", client.sent);
        assert_eq!(client.sent + client.dropped + client.queue.len() as u64, n);
        assert!(client.dropped > 0);
        // The newest message is the last queued; a partly written front is never dropped.
        assert_eq!(client.queue.back().unwrap()[0], (n - 1) as u8);
        drop(peer);
        // The peer gone: the client is found gone (after its unread data is refused).
        let gone = (0..100).any(|_| {
            std::thread::sleep(Duration::from_millis(5));
            !client.pump(&mut scratch)
        });
        assert!(gone);
    }
}
