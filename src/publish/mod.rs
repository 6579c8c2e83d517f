//! Publishing over iceoryx2 (zero-copy shared memory) to the cart's other processes, and the
//! subscriber side that `freehand subscribe` and the tests use.
//!
//! Services (docs/pose-stream.md), under a prefix (`freehand` on the cart), each paired with an
//! event service of the same name that is notified after every send so that a subscriber can
//! sleep until something arrives:
//!
//! - `<prefix>/pose`: a [`PoseSample`] per frame and per revision; history 1 (a late subscriber
//!   gets the latest), safe overflow (a slow subscriber loses its oldest samples, never blocks
//!   the daemon);
//! - `<prefix>/envelope`: each envelope frame as an `[f32]` slice with an [`EnvelopeHeader`];
//! - `<prefix>/status`: the [`Status`] counters, once a second and on a change of state;
//! - `<prefix>/control`: an event service only; its event ids are requests ([`control`]).
//!
//! The daemon creates the services (it sets history and buffer sizes); clients open them.
//! `ipc` ports are not `Send`: every thread that publishes makes its own node.

pub mod payload;

pub use payload::{control, flags, state, EnvelopeHeader, PoseSample, Status};

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use std::fmt::Display;
use std::time::Duration;

/// Why a service could not be created, opened or used; names the service.
#[derive(Debug, thiserror::Error)]
#[error("iceoryx2 service {service}: {what}: {reason}")]
pub struct PublishError {
    pub service: String,
    pub what: &'static str,
    pub reason: String,
}

fn failed(service: &str, what: &'static str, e: impl Display) -> PublishError {
    PublishError {
        service: service.to_string(),
        what,
        reason: e.to_string(),
    }
}

/// Samples a pose subscriber's buffer holds: a sweep's final revisions arrive at once.
pub const POSE_BUFFER: usize = 2048;
const STATUS_BUFFER: usize = 16;
const ENVELOPE_BUFFER: usize = 4;

/// The services' names under a prefix.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ServiceNames {
    prefix: String,
}

impl ServiceNames {
    pub fn new(prefix: &str) -> ServiceNames {
        ServiceNames {
            prefix: prefix.trim_end_matches('/').to_string(),
        }
    }

    /// Whether `prefix` makes valid service names.
    pub fn check_prefix(prefix: &str) -> Result<(), PublishError> {
        service_name(&ServiceNames::new(prefix).control()).map(|_| ())
    }

    pub fn pose(&self) -> String {
        format!("{}/pose", self.prefix)
    }

    pub fn envelope(&self) -> String {
        format!("{}/envelope", self.prefix)
    }

    pub fn status(&self) -> String {
        format!("{}/status", self.prefix)
    }

    pub fn control(&self) -> String {
        format!("{}/control", self.prefix)
    }
}

/// A node for this thread (iceoryx2's own signal handling off: the daemon has its own).
pub fn node(name: &str) -> Result<Node<ipc::Service>, PublishError> {
    let node_name = NodeName::new(name).map_err(|e| failed(name, "node name", e))?;
    NodeBuilder::new()
        .name(&node_name)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| failed(name, "create node", e))
}

fn service_name(name: &str) -> Result<ServiceName, PublishError> {
    ServiceName::new(name).map_err(|e| failed(name, "service name", e))
}

fn notifier(node: &Node<ipc::Service>, name: &str) -> Result<Notifier<ipc::Service>, PublishError> {
    node.service_builder(&service_name(name)?)
        .event()
        .open_or_create()
        .map_err(|e| failed(name, "event service", e))?
        .notifier_builder()
        .create()
        .map_err(|e| failed(name, "notifier", e))
}

fn listener(node: &Node<ipc::Service>, name: &str) -> Result<Listener<ipc::Service>, PublishError> {
    node.service_builder(&service_name(name)?)
        .event()
        .open_or_create()
        .map_err(|e| failed(name, "event service", e))?
        .listener_builder()
        .create()
        .map_err(|e| failed(name, "listener", e))
}

/// A fixed-size payload's publisher with its notifier.
pub struct FixedPublisher<T: std::fmt::Debug + ZeroCopySend + Copy + 'static> {
    name: String,
    publisher: Publisher<ipc::Service, T, ()>,
    notifier: Notifier<ipc::Service>,
}

impl<T: std::fmt::Debug + ZeroCopySend + Copy + 'static> FixedPublisher<T> {
    fn create(
        node: &Node<ipc::Service>,
        name: String,
        buffer: usize,
    ) -> Result<FixedPublisher<T>, PublishError> {
        let service = node
            .service_builder(&service_name(&name)?)
            .publish_subscribe::<T>()
            .history_size(1)
            .subscriber_max_buffer_size(buffer)
            .enable_safe_overflow(true)
            .max_subscribers(16)
            .open_or_create()
            .map_err(|e| failed(&name, "publish-subscribe service", e))?;
        let publisher = service
            .publisher_builder()
            .create()
            .map_err(|e| failed(&name, "publisher", e))?;
        let notifier = notifier(node, &name)?;
        Ok(FixedPublisher {
            name,
            publisher,
            notifier,
        })
    }

    /// Sends a copy of `value` and wakes the subscribers.
    pub fn send(&self, value: &T) -> Result<(), PublishError> {
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| failed(&self.name, "loan", e))?;
        sample
            .write_payload(*value)
            .send()
            .map_err(|e| failed(&self.name, "send", e))?;
        self.notifier
            .notify()
            .map_err(|e| failed(&self.name, "notify", e))?;
        Ok(())
    }
}

pub type PosePublisher = FixedPublisher<PoseSample>;
pub type StatusPublisher = FixedPublisher<Status>;

impl PosePublisher {
    pub fn create_pose(
        node: &Node<ipc::Service>,
        names: &ServiceNames,
    ) -> Result<Self, PublishError> {
        FixedPublisher::create(node, names.pose(), POSE_BUFFER)
    }
}

impl StatusPublisher {
    pub fn create_status(
        node: &Node<ipc::Service>,
        names: &ServiceNames,
    ) -> Result<Self, PublishError> {
        FixedPublisher::create(node, names.status(), STATUS_BUFFER)
    }
}

/// The envelope frames' publisher: a slice of a size fixed at creation (the frame's).
pub struct EnvelopePublisher {
    name: String,
    publisher: Publisher<ipc::Service, [f32], EnvelopeHeader>,
    notifier: Notifier<ipc::Service>,
    len: usize,
}

impl EnvelopePublisher {
    /// For frames of `len` intensities.
    pub fn create(
        node: &Node<ipc::Service>,
        names: &ServiceNames,
        len: usize,
    ) -> Result<EnvelopePublisher, PublishError> {
        let name = names.envelope();
        let service = node
            .service_builder(&service_name(&name)?)
            .publish_subscribe::<[f32]>()
            .user_header::<EnvelopeHeader>()
            .history_size(1)
            .subscriber_max_buffer_size(ENVELOPE_BUFFER)
            .enable_safe_overflow(true)
            .max_subscribers(8)
            .open_or_create()
            .map_err(|e| failed(&name, "publish-subscribe service", e))?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(len)
            .allocation_strategy(AllocationStrategy::Static)
            .create()
            .map_err(|e| failed(&name, "publisher", e))?;
        let notifier = notifier(node, &name)?;
        Ok(EnvelopePublisher {
            name,
            publisher,
            notifier,
            len,
        })
    }

    /// The frame length this publisher was made for.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Sends one frame (`data.len()` must be the publisher's length).
    pub fn send(&self, header: EnvelopeHeader, data: &[f32]) -> Result<(), PublishError> {
        let mut sample = self
            .publisher
            .loan_slice_uninit(data.len())
            .map_err(|e| failed(&self.name, "loan", e))?;
        *sample.user_header_mut() = header;
        sample
            .write_from_slice(data)
            .send()
            .map_err(|e| failed(&self.name, "send", e))?;
        self.notifier
            .notify()
            .map_err(|e| failed(&self.name, "notify", e))?;
        Ok(())
    }
}

/// The daemon's side of the control service: requests as event ids.
pub struct ControlListener {
    name: String,
    listener: Listener<ipc::Service>,
}

impl ControlListener {
    pub fn create(
        node: &Node<ipc::Service>,
        names: &ServiceNames,
    ) -> Result<ControlListener, PublishError> {
        let name = names.control();
        let listener = listener(node, &name)?;
        Ok(ControlListener { name, listener })
    }

    /// Calls `request` for every pending request (non-blocking).
    pub fn poll(&self, mut request: impl FnMut(usize)) -> Result<(), PublishError> {
        self.listener
            .try_wait(|a| request(a.id.as_value()))
            .map_err(|e| failed(&self.name, "wait", e))?;
        Ok(())
    }
}

/// Sends one control request (`freehand control`).
pub fn send_control(names: &ServiceNames, request: usize) -> Result<(), PublishError> {
    let node = node("freehand-control")?;
    let name = names.control();
    let notifier = notifier(&node, &name)?;
    notifier
        .notify_with_custom_event_id(EventId::new(request))
        .map_err(|e| failed(&name, "notify", e))?;
    Ok(())
}

/// Drains with `drain`; when it found nothing, waits up to `timeout` on `listener` and drains
/// again. Returns how many samples there were.
fn wait_and_drain(
    name: &str,
    listener: &Listener<ipc::Service>,
    timeout: Duration,
    mut drain: impl FnMut() -> Result<usize, PublishError>,
) -> Result<usize, PublishError> {
    let mut n = drain()?;
    if n == 0 {
        listener
            .timed_wait(|_| {}, timeout)
            .map_err(|e| failed(name, "wait", e))?;
        n = drain()?;
    }
    Ok(n)
}

/// A subscriber of a fixed-size payload with the listener of its event service.
pub struct FixedSubscriber<T: std::fmt::Debug + ZeroCopySend + Copy + 'static> {
    name: String,
    subscriber: Subscriber<ipc::Service, T, ()>,
    listener: Listener<ipc::Service>,
}

impl<T: std::fmt::Debug + ZeroCopySend + Copy + 'static> FixedSubscriber<T> {
    /// Opens the daemon's service `name` (it must exist: the daemon creates it).
    pub fn open(node: &Node<ipc::Service>, name: String) -> Result<Self, PublishError> {
        let service = node
            .service_builder(&service_name(&name)?)
            .publish_subscribe::<T>()
            .open()
            .map_err(|e| failed(&name, "open", e))?;
        let subscriber = service
            .subscriber_builder()
            .create()
            .map_err(|e| failed(&name, "subscriber", e))?;
        let listener = listener(node, &name)?;
        Ok(FixedSubscriber {
            name,
            subscriber,
            listener,
        })
    }

    /// Hands every received sample to `f`, waiting up to `timeout` for a notification when
    /// none is there; returns how many there were.
    pub fn receive(&self, timeout: Duration, mut f: impl FnMut(&T)) -> Result<usize, PublishError> {
        wait_and_drain(&self.name, &self.listener, timeout, || {
            let mut n = 0;
            while let Some(sample) = self
                .subscriber
                .receive()
                .map_err(|e| failed(&self.name, "receive", e))?
            {
                f(&sample);
                n += 1;
            }
            Ok(n)
        })
    }
}

/// The envelope service's subscriber.
pub struct EnvelopeSubscriber {
    name: String,
    subscriber: Subscriber<ipc::Service, [f32], EnvelopeHeader>,
    listener: Listener<ipc::Service>,
}

impl EnvelopeSubscriber {
    pub fn open(
        node: &Node<ipc::Service>,
        names: &ServiceNames,
    ) -> Result<EnvelopeSubscriber, PublishError> {
        let name = names.envelope();
        let service = node
            .service_builder(&service_name(&name)?)
            .publish_subscribe::<[f32]>()
            .user_header::<EnvelopeHeader>()
            .open()
            .map_err(|e| failed(&name, "open", e))?;
        let subscriber = service
            .subscriber_builder()
            .create()
            .map_err(|e| failed(&name, "subscriber", e))?;
        let listener = listener(node, &name)?;
        Ok(EnvelopeSubscriber {
            name,
            subscriber,
            listener,
        })
    }

    /// As [`FixedSubscriber::receive`], with each frame's header and intensities.
    pub fn receive(
        &self,
        timeout: Duration,
        mut f: impl FnMut(&EnvelopeHeader, &[f32]),
    ) -> Result<usize, PublishError> {
        wait_and_drain(&self.name, &self.listener, timeout, || {
            let mut n = 0;
            while let Some(sample) = self
                .subscriber
                .receive()
                .map_err(|e| failed(&self.name, "receive", e))?
            {
                f(sample.user_header(), sample.payload());
                n += 1;
            }
            Ok(n)
        })
    }
}
