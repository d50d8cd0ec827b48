//! The camera encoder (REFERENCE section 7, CoBEVT's SinBEVT): each agent's camera images to its
//! BEV map. `resnet` is the image backbone (ResNet34, `encoder.encoder.*`); FAX follows it.

pub mod resnet;
