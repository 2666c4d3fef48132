//! A running rig's frames, over whichever transport carries them: iceoryx2
//! shared memory on this host, or Zenoh from other hosts (bridges, camera
//! hosts). Both give the same deliveries and per-camera counts.

use std::time::Duration;

use super::interrupt;
use crate::rig::Rig;
use crate::transport::contract::{Delivery, ReceiveCounts};
use crate::transport::ipc::{self, RigSubscriber, TransportOpenError};
use crate::transport::network::{self, Endpoints, NetworkCamera, NetworkError, NetworkSubscriber};

/// Which transport a live rig's frames come over.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub enum Transport {
    /// iceoryx2 shared memory: the camera processes run on this host.
    #[default]
    SharedMemory,
    /// Zenoh over TCP: cameras (or bridges of their hosts' shared memory)
    /// on other hosts.
    Zenoh(Endpoints),
}

/// Why a live rig could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum LiveRigError {
    /// iceoryx2 could not be set up.
    #[error(transparent)]
    SharedMemory(#[from] TransportOpenError),
    /// Zenoh could not be set up.
    #[error(transparent)]
    Network(#[from] NetworkError),
}

/// A rig's subscriptions on one transport.
pub enum LiveRig {
    /// On this host's shared memory.
    SharedMemory {
        /// This process's iceoryx2 node (it also notices SIGINT/SIGTERM).
        node: iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
        /// One subscriber per camera.
        subscriber: RigSubscriber,
    },
    /// Over the network.
    Network {
        /// This process's Zenoh session (dropping it closes it).
        session: zenoh::Session,
        /// One subscriber per camera.
        subscriber: NetworkSubscriber,
    },
}

impl LiveRig {
    /// Subscribes to every camera of `rig` over `transport`; `process` names
    /// this process's iceoryx2 node.
    pub fn open(rig: &Rig, transport: &Transport, process: &str) -> Result<LiveRig, LiveRigError> {
        match transport {
            Transport::SharedMemory => {
                let node = ipc::create_node(&format!("{process}-{}", std::process::id()))?;
                let subscriber = RigSubscriber::open(&node, rig)?;
                Ok(LiveRig::SharedMemory { node, subscriber })
            }
            Transport::Zenoh(endpoints) => {
                // No iceoryx2 node to notice signals: this process's own flag does.
                interrupt::stop_on_signals();
                let session = network::open_session(endpoints)?;
                let subscriber = NetworkSubscriber::open(&session, rig)?;
                Ok(LiveRig::Network {
                    session,
                    subscriber,
                })
            }
        }
    }

    /// Moves every queued frame of every camera into `out`, one of each
    /// camera in turn; returns how many.
    pub fn receive_into(&mut self, out: &mut Vec<Delivery>) -> usize {
        match self {
            LiveRig::SharedMemory { subscriber, .. } => subscriber.receive_into(out),
            LiveRig::Network { subscriber, .. } => subscriber.receive_into(out),
        }
    }

    /// Waits `timeout` for frames to arrive; false once SIGINT or SIGTERM
    /// asked to stop.
    pub fn wait(&self, timeout: Duration) -> bool {
        match self {
            LiveRig::SharedMemory { node, .. } => node.wait(timeout).is_ok(),
            LiveRig::Network { .. } => {
                std::thread::sleep(timeout);
                !interrupt::requested()
            }
        }
    }

    /// Per camera (rig order), what its transport delivered.
    pub fn counts(&self) -> &[ReceiveCounts] {
        match self {
            LiveRig::SharedMemory { subscriber, .. } => subscriber.counts(),
            LiveRig::Network { subscriber, .. } => subscriber.counts(),
        }
    }

    /// Per camera (rig order), why it could not be subscribed to.
    pub fn unavailable(&self) -> Vec<Option<String>> {
        match self {
            LiveRig::SharedMemory { subscriber, .. } => subscriber.unavailable().to_vec(),
            LiveRig::Network { subscriber, .. } => vec![None; subscriber.counts().len()],
        }
    }

    /// Per camera (rig order), the hosts its frames came from and its clock
    /// against this host's, over the network.
    pub fn network_cameras(&self) -> Option<Vec<NetworkCamera>> {
        match self {
            LiveRig::SharedMemory { .. } => None,
            LiveRig::Network { subscriber, .. } => Some(subscriber.cameras()),
        }
    }
}
